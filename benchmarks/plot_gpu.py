"""Scaling plots from GPU suite logs: ``python -m benchmarks.plot_gpu RESULTS.jsonl [MORE.jsonl …] OUT.png``.

Time per call against the number of scenarios (NSGA-II, 120 × 2000) and rollouts (MJX, 600 steps),
log-log, one series per log (labelled by its file name and the card its "device" record names, so that
logs from different cards can share a plot), with the ideal linear line through the largest batch of
the last log.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv=None):
    from matplotlib.figure import Figure

    args = argv or sys.argv[1:]
    if len(args) < 2:
        raise SystemExit("usage: python -m benchmarks.plot_gpu RESULTS.jsonl [MORE.jsonl ...] OUT.png")
    *srcs, dst = args
    logs = []
    for s in srcs:
        recs = [json.loads(line) for line in open(s) if line.strip()]
        kind = next((r["kind"] for r in recs if r.get("section") == "device"), "card not logged")
        logs.append((f"{Path(s).stem} ({kind})", recs))
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    for ax, sec, label in ((axes[0], "nsga2", "NSGA-II scenarios (120 × 2000)"),
                           (axes[1], "mjx", "MJX rollouts (600 steps)")):
        last = None
        for name, recs in logs:
            pts = sorted((r["batch"], r["median_s"]) for r in recs if r.get("section") == sec and "median_s" in r)
            if not pts:
                continue
            b, t = zip(*pts)
            ax.loglog(b, t, "o-", label=name)
            for x, y in pts:
                ax.annotate(f"{x / y:,.0f}/s", (x, y), textcoords="offset points", xytext=(4, -12), fontsize=8)
            last = pts
        if last is None:
            continue
        xs = sorted({r["batch"] for _, recs in logs for r in recs if r.get("section") == sec and "median_s" in r})
        ax.loglog(xs, [last[-1][1] * x / last[-1][0] for x in xs], "k--", lw=0.8, label="linear through the largest batch")
        ax.set(xlabel=label, ylabel="seconds per call", title=sec)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(dst, dpi=100)


if __name__ == "__main__":
    main()
