"""Figure tests of the solve and validation plots, from small tables (no solver, no simulation): panels,
labels, legends and scales, not pixels."""

import math
from types import SimpleNamespace

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg


def test_fronts_png_names_its_lines_and_each_stages_grasp_quality():
    from jaxgrasp.plots import solve_fronts_figure

    F = np.stack([np.linspace(2, 4, 6), -np.linspace(0.05, 0.6, 6)], 1)
    res = SimpleNamespace(front_mask=np.ones((2, 6), bool), front_objectives=np.stack([F, F]),
                          evaluation=SimpleNamespace(objectives=np.array([[2.5, -0.2], [3.0, -0.4]])))
    rows = [{"psi_star": 2.0, "status": "feasible"}, {"psi_star": math.nan, "status": "infeasible"}]
    table = [{"sigma_min_G": 1.2247, "ferrari_canny_eps": 0.2759}, {"sigma_min_G": 1.2247, "ferrari_canny_eps": 0.2759}]
    fig = solve_fronts_figure(res, rows, ["hold", "pull"], table)
    FigureCanvasAgg(fig).draw()
    a, b = fig.axes
    assert a.get_title() == "hold — feasible\nσ_min(G) 1.22, ε 0.276"
    assert [t.get_text() for t in a.get_legend().get_texts()] == ["first front", "selected", "Ψ* (min-Ψ optimum, SOCP)"]
    assert [t.get_text() for t in b.get_legend().get_texts()] == ["first front", "selected"]  # no Ψ*: no line
    assert a.get_xlabel() == "Ψ = Σ Q f_z²  [N²]" and a.get_ylabel().startswith("Φ (−1")


def test_validation_png_sets_simulated_against_planned_and_counts_what_held():
    from jaxgrasp.sim.validate import validation_figure

    out = []
    for i, (stage, held) in enumerate([("hold", True), ("hold", True), ("pull", True), ("pull", False)]):
        out.append({"stage": stage, "radius": 0.03 + 0.01 * i, "held": held, "slip_mm": 0.05 if held else 12.0,
                    **{f"planned_fz_{j}": 1.0 + i for j in (1, 2, 3)}, **{f"sim_fz_{j}": 1.0 + i for j in (1, 2, 3)}})
    out.append({"stage": "pull", "radius": 0.08, "held": "", "slip_mm": math.nan,  # infeasible: not simulated
                **{f"planned_fz_{j}": math.nan for j in (1, 2, 3)}, **{f"sim_fz_{j}": math.nan for j in (1, 2, 3)}})
    fig = validation_figure(out, 3, 2.0)
    FigureCanvasAgg(fig).draw()
    forces, slip = fig.axes
    assert forces.get_xlabel() == "planned normal force [N]" and forces.get_ylabel() == "simulated normal force [N]"
    assert [t.get_text() for t in forces.get_legend().get_texts()] == ["hold", "pull", "simulated = planned"]
    assert [t.get_text() for t in slip.get_legend().get_texts()] == [
        "hold: held 2 of 2", "pull: held 1 of 2", "pull: dropped 1", "slip tolerance 2 mm"]
    assert slip.get_xlabel() == "fruit radius [cm]" and slip.get_xlim()[1] < 10  # centimetres, not metres
