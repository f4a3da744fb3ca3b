"""Plots of a sweep: maps over two swept values, per-finger forces, a few fronts, convergence curves."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .pipeline.outputs import save_figure


def Figure(**kw):
    """A figure without pyplot, so that a caller's backend (a notebook's inline one) is left alone."""
    from matplotlib.figure import Figure as _Figure

    return _Figure(**kw)


# How each swept input is shown: (axis label, factor from SI to the unit shown, short name for legends).
INPUTS = {"radius": ("fruit radius [cm]", 100.0, "r {:.3g} cm"), "friction": ("friction μ", 1.0, "μ {:.3g}"),
          "mass": ("fruit mass [g]", 1000.0, "m {:.3g} g"), "grasp_limit": ("bruise limit f_g [N]", 1.0, "f_g {:.3g} N"),
          "manipulation_limit": ("tangential limit f_m [N]", 1.0, "f_m {:.3g} N"),
          "min_normal": ("minimum normal force [N]", 1.0, "f_min {:.3g} N"),
          "aspect_ratio": ("aspect ratio c / a (same volume)", 1.0, "c/a {:.3g}")}
FORCE_RESOLUTION_N = 1e-3  # forces below this are drawn as 0 (the plan's solver tolerance is 1e-6 N)
PHI_RESOLUTION = 1e-3  # Φ within this of the cone edge is drawn as 0
ANNOTATE_CELLS = 64  # heat maps with at most this many cells print each cell's value


def _peak_normal(row, k):
    return max(row[f"fz_{i}"] for i in range(1, k + 1))


def _varying(table, derived=()):
    """The swept inputs, in :data:`INPUTS` order; ``derived``: inputs set from another (a mass from the radius by
    ``[sweep] density``), left out."""
    return [key for key in INPUTS if key not in derived and table and key in table[0]
            and len({round(float(r[key]), 12) for r in table}) > 1]


def _loaded(rows) -> bool:
    """Whether a stage's rows have a load (a non-zero stage wrench, gravity included)."""
    return any(abs(float(r.get(c, 0.0) or 0.0)) > 0 for r in rows for c in ("wx", "wy", "wz", "tx", "ty", "tz"))


def loaded_stages(table, stages):
    """The stages with a load; a stage without one (the fruit held still, nothing to resist) is left out of the
    force plots: its forces are ``min_normal`` everywhere. All stages where none has a load."""
    shown = [s for s in stages if _loaded([r for r in table if r["stage"] == s])]
    return shown or list(stages)


def _is_grid(rows, keys) -> bool:
    return len(keys) >= 2 and len({float(r[keys[0]]) for r in rows}) * len({float(r[keys[1]]) for r in rows}) == len(rows)


def _describe(row, keys):
    return ", ".join(INPUTS[key][2].format(float(row[key]) * INPUTS[key][1]) for key in keys)


def _grid_panel(fig, ax, rows, keys, value, vmin, vmax, cmap, unit, resolution):
    """One stage's values over one or two swept inputs; infeasible rows marked, never dropped."""
    ok = [r for r in rows if r["status"] == "feasible"]
    bad = [r for r in rows if r["status"] != "feasible"]

    def shown(r):
        v = float(value(r))
        return 0.0 if abs(v) < resolution else v  # nan stays nan: not drawn

    if len(keys) >= 2:
        xk, yk = keys[0], keys[1]
        fx, fy = INPUTS[xk][1], INPUTS[yk][1]
        xs = sorted({float(r[xk]) for r in rows})
        ys = sorted({float(r[yk]) for r in rows})
        if len(xs) * len(ys) == len(rows):  # a grid: a heat map
            Z = np.full((len(ys), len(xs)), np.nan)
            for r in ok:
                Z[ys.index(float(r[yk])), xs.index(float(r[xk]))] = shown(r)
            im = ax.pcolormesh(_edges(np.array(xs) * fx), _edges(np.array(ys) * fy), Z, shading="flat", cmap=cmap,
                               vmin=vmin, vmax=vmax)
            if len(xs) * len(ys) <= ANNOTATE_CELLS:  # a small grid: the value in each cell
                for iy, y in enumerate(ys):
                    for ix, x in enumerate(xs):
                        if np.isfinite(Z[iy, ix]):
                            dark = (Z[iy, ix] - vmin) / (vmax - vmin) < 0.6
                            ax.text(x * fx, y * fy, f"{Z[iy, ix]:.2g}" if abs(Z[iy, ix]) < 10 else f"{Z[iy, ix]:.0f}",
                                    ha="center", va="center", fontsize=6, color="white" if dark else "black")
        else:  # random samples: a scatter
            im = ax.scatter([float(r[xk]) * fx for r in ok], [float(r[yk]) * fy for r in ok],
                            c=[shown(r) for r in ok], s=12, cmap=cmap, vmin=vmin, vmax=vmax)
        cb = fig.colorbar(im, ax=ax, shrink=0.85)
        cb.set_label(unit, fontsize=7)
        cb.formatter.set_useOffset(False)
        cb.update_ticks()
        if bad:
            ax.scatter([float(r[xk]) * fx for r in bad], [float(r[yk]) * fy for r in bad], marker="x", c="red", s=22,
                       label=f"no feasible plan ({len(bad)})")
            ax.legend(fontsize=6, loc="upper right", framealpha=0.8)
        ax.set_xlabel(INPUTS[xk][0])
        ax.set_ylabel(INPUTS[yk][0])
    elif keys:
        xk = keys[0]
        f = INPUTS[xk][1]
        ax.plot([float(r[xk]) * f for r in ok], [shown(r) for r in ok], ".-")
        ax.set_ylim(vmin, vmax)
        for j, r in enumerate(bad):
            ax.axvline(float(r[xk]) * f, color="red", alpha=0.4, label="no feasible plan" if j == 0 else None)
        if bad:
            ax.legend(fontsize=6)
        ax.set_xlabel(INPUTS[xk][0])
        ax.set_ylabel(unit)
        ax.ticklabel_format(axis="y", useOffset=False)


def maps_figure(table, stages, k, grasp_limit, keys=None):
    """``sweep_maps.png``, for a grid over two swept inputs: per stage with a load, the largest commanded normal
    force and, where it varies, Φ, as heat maps (values printed in the cells of a small grid; cells without a
    feasible plan as red crosses, counted in the legend). None where fewer than two inputs are swept on a grid.

    Forces are coloured on 0 … f_g (N) and Φ on its physical range −1 … 0, so colours compare across
    panels and stages; values below the stated resolutions are drawn as 0.
    """
    keys = _varying(table) if keys is None else list(keys)
    stages = loaded_stages(table, stages)
    if not all(_is_grid([r for r in table if r["stage"] == name], keys) for name in stages):
        return None

    def phi(r):
        return float(r["phi"]) if _peak_normal(r, k) >= FORCE_RESOLUTION_N else float("nan")

    def varies(name):
        v = [phi(r) for r in table if r["stage"] == name and r["status"] == "feasible"]
        v = [x for x in v if np.isfinite(x)]
        return bool(v) and max(v) - min(v) > PHI_RESOLUTION

    phis = [name for name in stages if varies(name)]
    fig = Figure(figsize=(4.4 * len(stages), 3.7 * (2 if phis else 1)))
    axes = fig.subplots(2 if phis else 1, len(stages), squeeze=False)
    for s, name in enumerate(stages):
        rows = [r for r in table if r["stage"] == name]
        _grid_panel(fig, axes[0, s], rows, keys, lambda r: _peak_normal(r, k), 0.0, grasp_limit, "viridis",
                    "largest normal force [N]", FORCE_RESOLUTION_N)
        axes[0, s].set_title(f"{name}: largest normal force [N] (0 … f_g)", fontsize=8)
        if not phis:
            continue
        if name in phis:
            # Φ of forces below the force resolution is the direction of noise: not drawn.
            _grid_panel(fig, axes[1, s], rows, keys, phi, -1.0, 0.0, "magma",
                        "Φ (−1 along the normals, 0 on the cone edge)", PHI_RESOLUTION)
            axes[1, s].set_title(f"{name}: Φ; |Φ| < {PHI_RESOLUTION:g} shown as 0 (on the cone edge)", fontsize=8)
        else:
            axes[1, s].axis("off")
            axes[1, s].text(0.5, 0.5, f"{name}: Φ the same in every cell", ha="center", va="center",
                            transform=axes[1, s].transAxes, fontsize=8)
    fig.tight_layout()
    return fig


FINGER_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1)))
MARKERS = ("o", "s", "^", "v", "D")


def fingers_figure(table, stages, k, grasp_limit, fingers=None, keys=None):
    """``sweep_fingers.png``: what the hand is told. One panel per stage with a load: each finger's normal
    force (N, 0 … f_g) against the first swept input (the radius), a line style per finger and a colour per
    value of the other swept inputs (friction, …); rows without a feasible plan as red crosses on the axis."""
    from matplotlib.lines import Line2D

    keys = _varying(table) if keys is None else list(keys)
    names = list(fingers) if fingers else [f"contact {i}" for i in range(1, k + 1)]
    stages = loaded_stages(table, stages)
    fig = Figure(figsize=(4.6 * len(stages), 4.0))
    axes = fig.subplots(1, len(stages), squeeze=False)[0]
    xk = keys[0] if keys else None
    others = keys[1:]
    combos = sorted({tuple(round(float(r[c]), 9) for c in others) for r in table})
    many = len(combos) > 8  # random samples: the other input as a colour scale, points only
    cmap = _cmap("viridis" if many else "tab10")
    for ax, name in zip(axes, stages):
        rows = sorted([r for r in table if r["stage"] == name], key=lambda r: float(r[xk]) if xk else 0.0)
        fx = INPUTS[xk][1] if xk else 1.0
        x_of = (lambda r: float(r[xk]) * fx) if xk else (lambda r: 0.0)
        by_combo = {}  # the stage's feasible rows of each combination of the other inputs, in radius order
        for r in rows:
            if r["status"] == "feasible":
                by_combo.setdefault(tuple(round(float(r[c]), 9) for c in others), []).append(r)
        for ci, combo in enumerate(combos):
            ok = by_combo.get(combo, [])
            if many:
                lo, hi = min(c[0] for c in combos), max(c[0] for c in combos)
                colour = cmap((combo[0] - lo) / ((hi - lo) or 1.0))
            else:
                colour = cmap(ci % 10)
            for i in range(k):
                y = [float(r[f"fz_{i + 1}"]) for r in ok]
                ax.plot([x_of(r) for r in ok], y, ls="none" if many else FINGER_STYLES[i % 5],
                        marker=MARKERS[i % 5], ms=3, lw=1.1, color=colour)
        bad = [r for r in rows if r["status"] != "feasible"]
        if bad:
            ax.plot([x_of(r) for r in bad], [0.0] * len(bad), "x", color="red", ms=6, clip_on=False)
        ax.axhline(grasp_limit, color="0.4", lw=0.8, ls=(0, (2, 2)))
        ax.set_ylim(0.0, 1.05 * grasp_limit)
        ax.set_xlabel(INPUTS[xk][0] if xk else "")
        ax.set_ylabel("normal force [N]")
        ax.set_title(f"{name}: each finger's normal force [N]", fontsize=8)
        ax.grid(alpha=0.3)
        handles = [Line2D([], [], color="k", ls=FINGER_STYLES[i % 5], marker=MARKERS[i % 5], ms=3, label=names[i])
                   for i in range(k)]
        if others and not many:
            handles += [Line2D([], [], color=cmap(ci % 10), lw=3, label=_describe(dict(zip(others, combo)), others))
                        for ci, combo in enumerate(combos)]
        if bad:
            handles.append(Line2D([], [], ls="none", marker="x", color="red", label=f"no feasible plan ({len(bad)})"))
        handles.append(Line2D([], [], color="0.4", lw=0.8, ls=(0, (2, 2)), label=f"f_g = {grasp_limit:g} N"))
        ax.legend(handles=handles, fontsize=6, loc="upper left", framealpha=0.85)
    if others and many:
        import matplotlib as mpl

        lo, hi = min(c[0] for c in combos), max(c[0] for c in combos)
        sm = mpl.cm.ScalarMappable(norm=mpl.colors.Normalize(lo * INPUTS[others[0]][1], hi * INPUTS[others[0]][1]),
                                   cmap=cmap)
        cb = fig.colorbar(sm, ax=list(axes), shrink=0.85)
        cb.set_label(INPUTS[others[0]][0], fontsize=7)
    else:
        fig.tight_layout()
    return fig


def _cmap(name):
    import matplotlib as mpl

    return mpl.colormaps[name]


def _default_picks(n_sc):
    """The first, median and last scenario."""
    return sorted({0, n_sc // 2, n_sc - 1})


def fronts_figure(table, fronts, stages, picks=None):
    """``sweep_fronts.png``: the first fronts of a few scenarios; a scenario without a front is listed, not dropped."""
    keys = _varying(table)
    S = len(stages)
    picks = _default_picks(len(table) // S) if picks is None else picks
    fig = Figure(figsize=(4.4 * S, 3.8))
    axes = fig.subplots(1, S, squeeze=False)
    for s, name in enumerate(stages):
        ax = axes[0, s]
        for j in picks:
            i = j * S + s
            lab = _describe(table[i], keys[:2]) or f"scenario {j}"
            q = table[i].get("ferrari_canny_eps")
            if q is not None and np.isfinite(float(q)):  # the layout's grasp quality, as seed 2 reports it
                lab += f" (σ_min(G) {float(table[i]['sigma_min_G']):.3g}, ε {float(q):.3g})"
            F = np.asarray(fronts["objectives"][i])[np.asarray(fronts["mask"][i], bool)]
            if table[i]["status"] == "feasible" and len(F):
                o = np.argsort(F[:, 0])
                ax.plot(F[o, 0], F[o, 1], ".-", ms=3, lw=0.8, label=lab)
            else:
                ax.plot([], [], "x", color="red", label=f"{lab}: {table[i]['status']}, no front")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("Ψ = Σ Q f_z² [N²]")
        ax.set_ylabel("Φ (−1 along the normals, 0 on the cone edge)", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def convergence_figure(table, fronts, stages, picks=None):
    """``sweep_convergence.png``: best feasible Ψ per generation relative to the row's Ψ*, labelled by its inputs."""
    keys = _varying(table)
    S = len(stages)
    picks = _default_picks(len(table) // S) if picks is None else picks
    fig = Figure(figsize=(6.0, 3.8))
    ax = fig.subplots()
    for j in picks:
        for s in range(S):
            i = j * S + s
            star = float(table[i]["psi_star"])
            h = np.asarray(fronts["best_psi"][i], float)
            if np.isfinite(star) and star > 1e-3 and np.any(np.isfinite(h)):
                lab = ", ".join(x for x in (_describe(table[i], keys[:2]), stages[s]) if x)
                ax.semilogy(np.maximum((h - star) / star, 1e-7), lw=0.8, label=lab)
    ax.set_xlabel("generation")
    ax.set_ylabel("(best Ψ − Ψ*) / Ψ*  before polish")
    ax.grid(alpha=0.3, which="both")
    if ax.get_lines():
        ax.legend(fontsize=6)
    else:  # no row has a finite Ψ* > 0 (e.g. --no-certificate): say so rather than draw an empty legend
        ax.text(0.5, 0.5, "no row has a certified Ψ* > 0\n(run without --no-certificate)", ha="center",
                va="center", transform=ax.transAxes, fontsize=8)
    fig.tight_layout()
    return fig


def shape_figure(table, stages):
    """``sweep_shape.png``: per stage, the least squeeze Ψ (Ψ* where certified) over the swept shape."""
    keys = sorted(_varying(table), key=lambda k: k != "aspect_ratio")  # the shape along x
    fig = Figure(figsize=(4.4 * len(stages), 3.6))
    axes = fig.subplots(1, len(stages), squeeze=False)
    for s, name in enumerate(stages):  # each stage on its own scale from 0: their Ψ differ by orders of magnitude
        rows = [r for r in table if r["stage"] == name]
        top = max([float(r["psi"]) for r in rows if r["status"] == "feasible"] + [1e-3])
        _grid_panel(fig, axes[0, s], rows, keys,
                    lambda r: r["psi_star"] if r.get("psi_star") not in (None, "", "nan") and
                    np.isfinite(float(r["psi_star"])) else r["psi"], 0.0, 1.05 * top, "viridis", "Ψ [N²]", 0.0)
        axes[0, s].set_title(f"{name}: Ψ (Ψ* where certified) [N²]", fontsize=8)
    fig.tight_layout()
    return fig


def with_shape(table):
    """Rows of an ellipsoid's table with their ``aspect_ratio`` c / a (a sphere's rows unchanged)."""
    return [dict(r, aspect_ratio=float(f"{float(r['semi_axis_c']) / float(r['semi_axis_a']):.5g}"))  # float32 inputs
            if "semi_axis_a" in r else r for r in table]


def sweep_plots(out: Path, table, res, cfg) -> list[Path]:
    """Write ``sweep_fingers.png``, ``sweep_fronts.png`` and ``sweep_convergence.png``; ``sweep_maps.png`` where
    two inputs are swept on a grid, and ``sweep_shape.png`` where the fruit's aspect ratio was swept."""
    table = with_shape(table)
    k = cfg.contacts.count
    stages = [s.name for s in cfg.stages]
    fg = max(float(r["grasp_limit"]) for r in table)  # the colour scale's top: the largest bruise limit swept
    fronts = {"objectives": res.front_objectives, "mask": res.front_mask, "best_psi": res.best_psi}
    hand = getattr(cfg, "hand", None)
    fingers = hand.fingers if hand is not None else None
    sw = getattr(cfg, "source", {}).get("sweep", {}) if isinstance(getattr(cfg, "source", None), dict) else {}
    keys = _varying(table, derived=("mass",) if "density" in sw else ())
    figs = {"sweep_maps.png": maps_figure(table, stages, k, fg, keys),
            "sweep_fingers.png": fingers_figure(table, stages, k, fg, fingers, keys),
            "sweep_fronts.png": fronts_figure(table, fronts, stages),
            "sweep_convergence.png": convergence_figure(table, fronts, stages)}
    if "aspect_ratio" in keys:
        figs["sweep_shape.png"] = shape_figure(table, stages)
    figs = {name: fig for name, fig in figs.items() if fig is not None}
    written = []
    for name, fig in figs.items():
        save_figure(out / name, fig, dpi=100)
        written.append(out / name)
    return written


def _edges(v):
    v = np.asarray(v, float)
    if len(v) == 1:
        half = 0.05 * abs(v[0]) or 0.5
        return np.array([v[0] - half, v[0] + half])
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def plot_fronts(path: Path, res, rows, stage_names, table=None):
    save_figure(path, solve_fronts_figure(res, rows, stage_names, table))


def solve_fronts_figure(res, rows, stage_names, table=None):
    """``fronts.png``: each stage's first front (Ψ, Φ) of the search, the selected point (the forces written:
    with ``[robust]`` the robust plan's Ψ and Φ) and Ψ*, the certified min-Ψ optimum at the row's layout (a
    robust plan costs more: its point lies right of the line). ``table``: the forces.csv rows, whose grasp
    quality (σ_min(G), Ferrari–Canny ε) goes in each title."""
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
            ax.axvline(rows[s]["psi_star"], color="k", ls="--", lw=0.8, label="Ψ* (min-Ψ optimum, SOCP)")
        q = ""
        if table is not None and "sigma_min_G" in table[s]:
            q = f"\nσ_min(G) {table[s]['sigma_min_G']:.3g}, ε {table[s]['ferrari_canny_eps']:.3g}"
        ax.set_title(f"{stage_names[s]} — {rows[s]['status']}{q}", fontsize=9)
        ax.set_xlabel("Ψ = Σ Q f_z²  [N²]")
        ax.set_ylabel("Φ (−1 along normals, 0 cone edge)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
