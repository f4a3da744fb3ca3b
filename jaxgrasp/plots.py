"""Plots of a sweep: maps over two swept values, per-finger forces, a few fronts, convergence curves."""

from __future__ import annotations

import math
from collections.abc import Mapping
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
ANNOTATE_CELLS = 64  # heat maps with at most this many cells print each cell's value and cross its infeasible cells
NO_PLAN_GREY = "0.72"  # a larger heat map's cells without a feasible plan: grey, which neither viridis nor magma holds


class Columns(Mapping):
    """Named columns, each made (converted from Arrow, or selected from other columns) when first read and kept:
    a figure reads a few of a forces table's fifty columns."""

    def __init__(self, names, make):
        self._names, self._make, self._made = list(names), make, {}

    def __getitem__(self, name):
        if name not in self._made:
            if name not in self._names:
                raise KeyError(name)
            self._made[name] = self._make(name)
        return self._made[name]

    def __contains__(self, name):
        return name in self._names

    def __iter__(self):
        return iter(self._names)

    def __len__(self):
        return len(self._names)


def columns(table) -> Mapping:
    """A forces table as NumPy columns: an Arrow table (:func:`jaxgrasp.pipeline.outputs.force_table`, a Parquet file
    read back), rows as dicts (a CSV read back: numbers as text are read as numbers), or columns already."""
    import pyarrow as pa

    if isinstance(table, Mapping):
        return table
    if isinstance(table, list):
        table = pa.Table.from_pylist(table)
    return Columns(table.column_names, lambda c: table.column(c).to_numpy(zero_copy_only=False))


def _num(cols, key, default=np.nan) -> np.ndarray:
    """Column ``key`` as floats (``default`` where the table has no such column; a missing value NaN)."""
    if key not in cols:
        return np.full(_len(cols), default, float)
    v = cols[key]
    if v.dtype == object:
        v = np.where([x is None or x == "" for x in v], np.nan, v)
    return np.asarray(v, float)


def _take(cols, mask) -> Columns:
    return Columns(cols, lambda c: cols[c][mask])


def _len(cols) -> int:
    return len(cols[next(iter(cols))]) if len(cols) else 0


def _feasible(cols) -> np.ndarray:
    return np.asarray(cols["status"]).astype(str) == "feasible"


def _peak_normal(cols, k) -> np.ndarray:
    """Each row's largest commanded normal force (NaN where it has no plan)."""
    return np.max(np.stack([_num(cols, f"fz_{i}") for i in range(1, k + 1)]), axis=0)


def _varying(table, derived=()):
    """The swept inputs, in :data:`INPUTS` order; ``derived``: inputs set from another (a mass from the radius by
    ``[sweep] density``), left out."""
    cols = columns(table)
    return [key for key in INPUTS if key not in derived and key in cols
            and len(np.unique(np.round(_num(cols, key), 12))) > 1]


def _loaded(cols) -> bool:
    """Whether a stage's rows have a load (a non-zero stage wrench, gravity included)."""
    return any(np.any(np.abs(np.nan_to_num(_num(cols, c, 0.0))) > 0) for c in ("wx", "wy", "wz", "tx", "ty", "tz"))


def _stage(cols, name) -> dict:
    return _take(cols, np.asarray(cols["stage"]).astype(str) == name)


def loaded_stages(table, stages):
    """The stages with a load; a stage without one (the fruit held still, nothing to resist) is left out of the
    force plots: its forces are ``min_normal`` everywhere. All stages where none has a load."""
    cols = columns(table)
    shown = [s for s in stages if _loaded(_stage(cols, s))]
    return shown or list(stages)


def _is_grid(cols, keys) -> bool:
    return len(keys) >= 2 and (len(np.unique(_num(cols, keys[0]))) * len(np.unique(_num(cols, keys[1])))
                               == _len(cols))


def _row(cols, i) -> Columns:
    return Columns(cols, lambda c: cols[c][i])


def _describe(row, keys):
    return ", ".join(INPUTS[key][2].format(float(row[key]) * INPUTS[key][1]) for key in keys)


def _grid_panel(fig, ax, cols, keys, value, vmin, vmax, cmap, unit, resolution):
    """One stage's values (``value (n,)``) over one or two swept inputs; infeasible rows marked, never dropped."""
    ok = _feasible(cols)
    bad = ~ok
    v = np.asarray(value, float)
    shown = np.where(np.abs(v) < resolution, 0.0, v)  # nan stays nan: not drawn
    if len(keys) >= 2:
        xk, yk = keys[0], keys[1]
        fx, fy = INPUTS[xk][1], INPUTS[yk][1]
        x, y = _num(cols, xk), _num(cols, yk)
        xs, ys = np.unique(x), np.unique(y)
        grid = len(xs) * len(ys) == len(x)
        small = len(xs) * len(ys) <= ANNOTATE_CELLS
        if grid:  # a heat map
            Z = np.full((len(ys), len(xs)), np.nan)
            Z[np.searchsorted(ys, y[ok]), np.searchsorted(xs, x[ok])] = shown[ok]
            ex, ey = _edges(xs * fx), _edges(ys * fy)
            im = ax.pcolormesh(ex, ey, Z, shading="flat", cmap=cmap, vmin=vmin, vmax=vmax)
            if not small and bad.any():  # a large grid: its cells without a plan grey, each the size of a cell
                from matplotlib.colors import ListedColormap
                from matplotlib.patches import Patch

                N = np.full(Z.shape, np.nan)
                N[np.searchsorted(ys, y[bad]), np.searchsorted(xs, x[bad])] = 1.0
                ax.pcolormesh(ex, ey, N, shading="flat", cmap=ListedColormap([NO_PLAN_GREY]), vmin=0.0, vmax=1.0)
                ax.legend(handles=[Patch(facecolor=NO_PLAN_GREY, label=f"no feasible plan ({bad.sum()})")],
                          fontsize=6, loc="upper right", framealpha=0.8)
            if small:  # a small grid: the value in each cell
                for (iy, ix), z in np.ndenumerate(Z):
                    if np.isfinite(z):
                        dark = (z - vmin) / (vmax - vmin) < 0.6
                        ax.text(xs[ix] * fx, ys[iy] * fy, f"{z:.2g}" if abs(z) < 10 else f"{z:.0f}",
                                ha="center", va="center", fontsize=6, color="white" if dark else "black")
        else:  # random samples: a scatter
            im = ax.scatter(x[ok] * fx, y[ok] * fy, c=shown[ok], s=12, cmap=cmap, vmin=vmin, vmax=vmax)
        cb = fig.colorbar(im, ax=ax, shrink=0.85)
        cb.set_label(unit, fontsize=7)
        cb.formatter.set_useOffset(False)
        cb.update_ticks()
        if bad.any() and (small or not grid):  # crossed where the crosses stay apart: few cells, or samples
            ax.scatter(x[bad] * fx, y[bad] * fy, marker="x", c="red", s=22, label=f"no feasible plan ({bad.sum()})")
            ax.legend(fontsize=6, loc="upper right", framealpha=0.8)
        ax.set_xlabel(INPUTS[xk][0])
        ax.set_ylabel(INPUTS[yk][0])
    elif keys:
        xk = keys[0]
        f = INPUTS[xk][1]
        x = _num(cols, xk)
        ax.plot(x[ok] * f, shown[ok], ".-")
        ax.set_ylim(vmin, vmax)
        if bad.any():  # a red line at each input without a plan, spanning the panel
            ax.vlines(x[bad] * f, 0.0, 1.0, transform=ax.get_xaxis_transform(), color="red", alpha=0.4,
                      label="no feasible plan")
            ax.legend(fontsize=6)
        ax.set_xlabel(INPUTS[xk][0])
        ax.set_ylabel(unit)
        ax.ticklabel_format(axis="y", useOffset=False)


def maps_figure(table, stages, k, grasp_limit, keys=None):
    """``sweep_maps.png``, for a grid over two swept inputs: per stage with a load, the largest commanded normal
    force and, where it varies, Φ, as heat maps (on a grid of at most :data:`ANNOTATE_CELLS` cells, values printed in
    the cells and cells without a feasible plan crossed in red; on a larger one, those cells grey; counted in the
    legend). None where fewer than two inputs are swept on a grid.

    Forces are coloured on 0 … f_g (N) and Φ on its physical range −1 … 0, so colours compare across
    panels and stages; values below the stated resolutions are drawn as 0.
    """
    cols = columns(table)
    keys = _varying(cols) if keys is None else list(keys)
    stages = loaded_stages(cols, stages)
    if not all(_is_grid(_stage(cols, name), keys) for name in stages):
        return None

    def phi(c):
        return np.where(_peak_normal(c, k) >= FORCE_RESOLUTION_N, _num(c, "phi"), np.nan)

    def varies(name):
        c = _stage(cols, name)
        v = phi(c)[_feasible(c)]
        v = v[np.isfinite(v)]
        return bool(len(v)) and v.max() - v.min() > PHI_RESOLUTION

    phis = [name for name in stages if varies(name)]
    fig = Figure(figsize=(4.4 * len(stages), 3.7 * (2 if phis else 1)))
    axes = fig.subplots(2 if phis else 1, len(stages), squeeze=False)
    for s, name in enumerate(stages):
        c = _stage(cols, name)
        _grid_panel(fig, axes[0, s], c, keys, _peak_normal(c, k), 0.0, grasp_limit, "viridis",
                    "largest normal force [N]", FORCE_RESOLUTION_N)
        axes[0, s].set_title(f"{name}: largest normal force [N] (0 … f_g)", fontsize=8)
        if not phis:
            continue
        if name in phis:
            # Φ of forces below the force resolution is the direction of noise: not drawn.
            _grid_panel(fig, axes[1, s], c, keys, phi(c), -1.0, 0.0, "magma",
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

    cols = columns(table)
    keys = _varying(cols) if keys is None else list(keys)
    names = list(fingers) if fingers else [f"contact {i}" for i in range(1, k + 1)]
    stages = loaded_stages(cols, stages)
    fig = Figure(figsize=(4.6 * len(stages), 4.0))
    axes = fig.subplots(1, len(stages), squeeze=False)[0]
    xk = keys[0] if keys else None
    others = keys[1:]

    def combo_of(c):  # each row's values of the other swept inputs
        return np.round(np.stack([_num(c, o) for o in others], -1), 9) if others else np.zeros((_len(c), 0))

    combos = [tuple(v) for v in np.unique(combo_of(cols), axis=0)] if others else [()]
    many = len(combos) > 8  # random samples: the other input as a colour scale, points only
    cmap = _cmap("viridis" if many else "tab10")
    fx = INPUTS[xk][1] if xk else 1.0
    for ax, name in zip(axes, stages):
        c = _stage(cols, name)
        c = _take(c, np.argsort(_num(c, xk), kind="stable")) if xk else c
        x = _num(c, xk) * fx if xk else np.zeros(_len(c))
        ok, own = _feasible(c), combo_of(c)
        for ci, combo in enumerate(combos):
            # the stage's feasible rows of this combination of the other inputs, in radius order
            sel = ok & np.all(own == np.asarray(combo, float), axis=-1)
            if many:
                lo, hi = combos[0][0], combos[-1][0]
                colour = cmap((combo[0] - lo) / ((hi - lo) or 1.0))
            else:
                colour = cmap(ci % 10)
            for i in range(k):
                ax.plot(x[sel], _num(c, f"fz_{i + 1}")[sel], ls="none" if many else FINGER_STYLES[i % 5],
                        marker=MARKERS[i % 5], ms=3, lw=1.1, color=colour)
        bad = ~ok
        if bad.any():
            ax.plot(x[bad], np.zeros(bad.sum()), "x", color="red", ms=6, clip_on=False)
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
        if bad.any():
            handles.append(Line2D([], [], ls="none", marker="x", color="red", label=f"no feasible plan ({bad.sum()})"))
        handles.append(Line2D([], [], color="0.4", lw=0.8, ls=(0, (2, 2)), label=f"f_g = {grasp_limit:g} N"))
        ax.legend(handles=handles, fontsize=6, loc="upper left", framealpha=0.85)
    if others and many:
        import matplotlib as mpl

        lo, hi = combos[0][0], combos[-1][0]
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
    cols = columns(table)
    keys = _varying(cols)
    S = len(stages)
    picks = _default_picks(_len(cols) // S) if picks is None else picks
    fig = Figure(figsize=(4.4 * S, 3.8))
    axes = fig.subplots(1, S, squeeze=False)
    for s, name in enumerate(stages):
        ax = axes[0, s]
        for j in picks:
            i = j * S + s
            row = _row(cols, i)
            lab = _describe(row, keys[:2]) or f"scenario {j}"
            q = row.get("ferrari_canny_eps")
            if q is not None and np.isfinite(float(q)):  # the layout's grasp quality, as seed 2 reports it
                lab += f" (σ_min(G) {float(row['sigma_min_G']):.3g}, ε {float(q):.3g})"
            F = np.asarray(fronts["objectives"][i])[np.asarray(fronts["mask"][i], bool)]
            if row["status"] == "feasible" and len(F):
                o = np.argsort(F[:, 0])
                ax.plot(F[o, 0], F[o, 1], ".-", ms=3, lw=0.8, label=lab)
            else:
                ax.plot([], [], "x", color="red", label=f"{lab}: {row['status']}, no front")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("Ψ = Σ Q f_z² [N²]")
        ax.set_ylabel("Φ (−1 along the normals, 0 on the cone edge)", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def convergence_figure(table, fronts, stages, picks=None):
    """``sweep_convergence.png``: best feasible Ψ per generation relative to the row's Ψ*, labelled by its inputs."""
    cols = columns(table)
    keys = _varying(cols)
    S = len(stages)
    picks = _default_picks(_len(cols) // S) if picks is None else picks
    fig = Figure(figsize=(6.0, 3.8))
    ax = fig.subplots()
    for j in picks:
        for s in range(S):
            i = j * S + s
            star = float(_num(cols, "psi_star")[i])
            h = np.asarray(fronts["best_psi"][i], float)
            if np.isfinite(star) and star > 1e-3 and np.any(np.isfinite(h)):
                lab = ", ".join(x for x in (_describe(_row(cols, i), keys[:2]), stages[s]) if x)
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
    cols = columns(table)
    keys = sorted(_varying(cols), key=lambda k: k != "aspect_ratio")  # the shape along x
    fig = Figure(figsize=(4.4 * len(stages), 3.6))
    axes = fig.subplots(1, len(stages), squeeze=False)
    for s, name in enumerate(stages):  # each stage on its own scale from 0: their Ψ differ by orders of magnitude
        c = _stage(cols, name)
        psi, star = _num(c, "psi"), _num(c, "psi_star")
        top = max(np.max(psi[_feasible(c)], initial=1e-3), 1e-3)
        _grid_panel(fig, axes[0, s], c, keys, np.where(np.isfinite(star), star, psi), 0.0, 1.05 * top, "viridis",
                    "Ψ [N²]", 0.0)
        axes[0, s].set_title(f"{name}: Ψ (Ψ* where certified) [N²]", fontsize=8)
    fig.tight_layout()
    return fig


def with_shape(table) -> Mapping:
    """A table's columns with an ellipsoid's ``aspect_ratio`` c / a (a sphere's columns unchanged)."""
    cols = columns(table)
    if "semi_axis_a" not in cols:
        return cols
    ratio = _num(cols, "semi_axis_c") / _num(cols, "semi_axis_a")  # of float32 inputs: to 5 digits
    return Columns([*cols, "aspect_ratio"], lambda c: np.char.mod("%.5g", ratio).astype(float) if c == "aspect_ratio"
                   else cols[c])


def sweep_plots(out: Path, table, res, cfg, workers=None) -> list[Path]:
    """Write ``sweep_fingers.png``, ``sweep_fronts.png`` and ``sweep_convergence.png``; ``sweep_maps.png`` where
    two inputs are swept on a grid, and ``sweep_shape.png`` where the fruit's aspect ratio was swept. ``workers``: a
    :class:`~jaxgrasp.plot_workers.PlotWorkers` that draws them side by side (the same files), else drawn here."""
    if isinstance(table, list):  # rows as dicts: made columns once, for every figure
        import pyarrow as pa

        table = pa.Table.from_pylist(table)
    cols = with_shape(table)
    k = cfg.contacts.count
    stages = [s.name for s in cfg.stages]
    fg = float(np.max(_num(cols, "grasp_limit")))  # the colour scale's top: the largest bruise limit swept
    S = len(stages)
    # the fronts of the rows the fronts and convergence figures show (the first, median and last scenario)
    shown = (np.asarray(_default_picks(_len(cols) // S))[:, None] * S + np.arange(S)).ravel().tolist()
    fronts = {name: dict(zip(shown, np.asarray(a)[shown])) for name, a in
              (("objectives", res.front_objectives), ("mask", res.front_mask), ("best_psi", res.best_psi))}
    hand = getattr(cfg, "hand", None)
    fingers = hand.fingers if hand is not None else None
    sw = getattr(cfg, "source", {}).get("sweep", {}) if isinstance(getattr(cfg, "source", None), dict) else {}
    keys = _varying(cols, derived=("mass",) if "density" in sw else ())
    figs = {"sweep_maps.png": (maps_figure, (stages, k, fg, keys)),
            "sweep_fingers.png": (fingers_figure, (stages, k, fg, fingers, keys)),
            "sweep_fronts.png": (fronts_figure, (fronts, stages)),
            "sweep_convergence.png": (convergence_figure, (fronts, stages))}
    if "aspect_ratio" in keys:
        figs["sweep_shape.png"] = (shape_figure, (stages,))
    jobs = [(_draw, (out / name, fn, table, args)) for name, (fn, args) in figs.items()]
    drawn = workers.run(jobs) if workers is not None and len(workers) else [f(*a) for f, a in jobs]
    return [p for p in drawn if p is not None]


def _draw(path: Path, figure, table, args, dpi: int = 100) -> Path | None:
    """``figure(table's columns, *args)`` written to ``path``; None where the figure does not apply."""
    fig = figure(with_shape(table), *args)
    if fig is None:
        return None
    save_figure(path, fig, dpi=dpi)
    return path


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
    cols = columns(table) if table is not None else {}
    info = columns(rows)
    psi_star = _num(info, "psi_star")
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
        if math.isfinite(psi_star[s]):
            ax.axvline(psi_star[s], color="k", ls="--", lw=0.8, label="Ψ* (min-Ψ optimum, SOCP)")
        q = ""
        if "sigma_min_G" in cols:
            q = f"\nσ_min(G) {float(cols['sigma_min_G'][s]):.3g}, ε {float(cols['ferrari_canny_eps'][s]):.3g}"
        ax.set_title(f"{stage_names[s]} — {info['status'][s]}{q}", fontsize=9)
        ax.set_xlabel("Ψ = Σ Q f_z²  [N²]")
        ax.set_ylabel("Φ (−1 along normals, 0 cone edge)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
