"""Scaling plots from a GPU suite log: ``python -m benchmarks.plot_gpu RESULTS.jsonl OUT.png``.

Time per call against the number of scenarios (NSGA-II, 120 × 2000) and rollouts (MJX, 600 steps),
log-log, with the ideal linear line through the largest batch.
"""

from __future__ import annotations

import json
import sys


def main(argv=None):
    from matplotlib.figure import Figure

    src, dst = (argv or sys.argv[1:])[:2]
    recs = [json.loads(line) for line in open(src) if line.strip()]
    kind = next((r["kind"] for r in recs if r.get("section") == "device"), "?")
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    for ax, sec, label in ((axes[0], "nsga2", "NSGA-II scenarios (120 × 2000)"),
                           (axes[1], "mjx", "MJX rollouts (600 steps)")):
        pts = sorted((r["batch"], r["median_s"]) for r in recs if r.get("section") == sec and "median_s" in r)
        if not pts:
            continue
        b, t = zip(*pts)
        ax.loglog(b, t, "o-", label="measured")
        ax.loglog(b, [t[-1] * x / b[-1] for x in b], "k--", lw=0.8, label="linear through the largest batch")
        for x, y in pts:
            ax.annotate(f"{x / y:,.0f}/s", (x, y), textcoords="offset points", xytext=(4, -12), fontsize=8)
        ax.set(xlabel=label, ylabel="seconds per call", title=f"{sec} on {kind}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(dst, dpi=100)


if __name__ == "__main__":
    main()
