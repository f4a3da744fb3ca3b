"""Plots of a sweep: maps over two swept values, a few fronts, convergence curves."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .pipeline.outputs import save_figure


def Figure(**kw):
    """A figure without pyplot, so that a caller's backend (a notebook's inline one) is left alone."""
    from matplotlib.figure import Figure as _Figure

    return _Figure(**kw)


def _peak_normal(row, k):
    return max(row[f"fz_{i}"] for i in range(1, k + 1))


def sweep_plots(out: Path, table, res, cfg) -> list[Path]:
    """Write ``sweep_maps.png``, ``sweep_fronts.png`` and ``sweep_convergence.png``."""
    k = cfg.contacts.count
    stages = [s.name for s in cfg.stages]
    varying = [key for key in ("radius", "friction", "mass", "grasp_limit", "manipulation_limit", "min_normal")
               if len({r[key] for r in table}) > 1]
    written = []

    # 1. Maps (two varying values) or curves (one) of the peak normal force and Φ, per stage.
    fig = Figure(figsize=(4.3 * len(stages), 7.2))
    axes = fig.subplots(2, len(stages), squeeze=False)
    for s, name in enumerate(stages):
        rows = [r for r in table if r["stage"] == name]
        for row_i, (label, value) in enumerate((("peak normal force of the min-Ψ solution [N]", lambda r: _peak_normal(r, k)),
                                                 ("Φ (−1 along normals, 0 cone edge)", lambda r: r["phi"]))):
            ax = axes[row_i, s]
            ok = [r for r in rows if r["status"] == "feasible"]
            bad = [r for r in rows if r["status"] != "feasible"]
            if len(varying) >= 2:
                xk, yk = varying[0], varying[1]
                xs = sorted({r[xk] for r in rows})
                ys = sorted({r[yk] for r in rows})
                if len(xs) * len(ys) == len(rows):  # a grid: a heat map
                    Z = np.full((len(ys), len(xs)), np.nan)
                    for r in ok:
                        Z[ys.index(r[yk]), xs.index(r[xk])] = value(r)
                    im = ax.pcolormesh(_edges(xs), _edges(ys), Z, shading="flat", cmap="viridis")
                    fig.colorbar(im, ax=ax, shrink=0.85)
                else:  # random samples: a scatter
                    im = ax.scatter([r[xk] for r in ok], [r[yk] for r in ok], c=[value(r) for r in ok], s=12)
                    fig.colorbar(im, ax=ax, shrink=0.85)
                ax.scatter([r[xk] for r in bad], [r[yk] for r in bad], marker="x", c="red", s=18,
                           label="infeasible / unsolved")
                ax.set_xlabel(xk)
                ax.set_ylabel(yk)
                if bad:
                    ax.legend(fontsize=7, loc="upper right")
            elif varying:
                xk = varying[0]
                ax.plot([r[xk] for r in ok], [value(r) for r in ok], ".-")
                for r in bad:
                    ax.axvline(r[xk], color="red", alpha=0.3)
                ax.set_xlabel(xk)
                ax.set_ylabel(label.split(" [")[0])
            ax.set_title(f"{name}: {label}", fontsize=8)
    fig.tight_layout()
    p = out / "sweep_maps.png"
    fig.savefig(p, dpi=100)
    written.append(p)

    # 2. Fronts of a few scenarios (smallest, median and largest of the first varying value), per stage.
    S = len(stages)
    n_sc = len(table) // S
    picks = sorted({0, n_sc // 2, n_sc - 1})
    fig = Figure(figsize=(4.3 * S, 3.6))
    axes = fig.subplots(1, S, squeeze=False)
    for s, name in enumerate(stages):
        ax = axes[0, s]
        for j in picks:
            i = j * S + s
            m = res.front_mask[i]
            F = res.front_objectives[i][m]
            if len(F):
                o = np.argsort(F[:, 0])
                lab = ", ".join(f"{key} {table[i][key]:.3g}" for key in varying[:2]) or f"scenario {j}"
                ax.plot(F[o, 0], F[o, 1], ".-", ms=3, lw=0.8, label=lab)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("Ψ [N²]")
        ax.set_ylabel("Φ")
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(fontsize=6)
    fig.tight_layout()
    p = out / "sweep_fronts.png"
    fig.savefig(p, dpi=100)
    written.append(p)

    # 3. Convergence: best feasible Ψ per generation, relative to the row's Ψ*.
    fig = Figure(figsize=(5.5, 3.6))
    ax = fig.subplots()
    for j in picks:
        for s in range(S):
            i = j * S + s
            star = table[i]["psi_star"]
            h = res.best_psi[i]
            if np.isfinite(star) and star > 1e-3 and np.any(np.isfinite(h)):
                ax.semilogy(np.maximum((h - star) / star, 1e-7), lw=0.8, label=f"scenario {j}, {stages[s]}")
    ax.set_xlabel("generation")
    ax.set_ylabel("(best Ψ − Ψ*) / Ψ*  before polish")
    ax.grid(alpha=0.3, which="both")
    if ax.get_lines():
        ax.legend(fontsize=6)
    else:  # no row has a finite Ψ* > 0 (e.g. --no-certificate): say so rather than draw an empty legend
        ax.text(0.5, 0.5, "no row has a certified Ψ* > 0\n(run without --no-certificate)", ha="center",
                va="center", transform=ax.transAxes, fontsize=8)
    fig.tight_layout()
    p = out / "sweep_convergence.png"
    fig.savefig(p, dpi=100)
    written.append(p)
    return written


def _edges(v):
    v = np.asarray(v, float)
    if len(v) == 1:
        half = 0.05 * abs(v[0]) or 0.5
        return np.array([v[0] - half, v[0] + half])
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def plot_fronts(path: Path, res, rows, stage_names):
    """``fronts.png``: each stage's first front (Ψ, Φ), the selected point and Ψ*."""
    S = len(stage_names)
    fig = Figure(figsize=(4.2 * S, 3.6))
    axes = fig.subplots(1, S, squeeze=False)
    for s, ax in enumerate(axes[0]):
        m = res.front_mask[s]
        F = res.front_objectives[s][m]
        if len(F):
            o = np.argsort(F[:, 0])
            ax.plot(F[o, 0], F[o, 1], ".-", ms=4, lw=0.8, label="first front")
        sel = res.evaluation.objectives[s]
        ax.plot(sel[0], sel[1], "r*", ms=11, label="selected")
        if math.isfinite(rows[s]["psi_star"]):
            ax.axvline(rows[s]["psi_star"], color="k", ls="--", lw=0.8, label="Ψ* (SOCP)")
        ax.set_title(f"{stage_names[s]} — {rows[s]['status']}")
        ax.set_xlabel("Ψ = Σ Q f_z²  [N²]")
        ax.set_ylabel("Φ (−1 along normals, 0 cone edge)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(path, fig)
