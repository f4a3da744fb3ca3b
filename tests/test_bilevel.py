"""The bilevel layout search: contact coordinates searched, each layout's forces its convex optimum."""

import csv
import tomllib
from pathlib import Path

import numpy as np
import pytest

from jaxgrasp.pipeline.config import ConfigError, parse_config
from jaxgrasp.pipeline.sweep import run_solve

CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "peach_search_bilevel.toml"


def test_the_answer_is_the_convex_optimum_at_the_layout_it_found(tmp_path):
    data = tomllib.loads(CONFIG.read_text())
    data["stages"] = [s for s in data["stages"] if s["name"] == "picking"]
    data["solver"] |= dict(population=16, generations=12)
    run_solve(parse_config(data), tmp_path, certificate="clarabel", log=lambda *a: None)
    row = next(csv.DictReader(open(tmp_path / "forces.csv")))
    assert row["status"] == "feasible", row["reason"]
    # Clarabel, from the layout's own grasp matrix, certifies the answer optimal at that layout.
    psi, psi_star = float(row["psi"]), float(row["psi_star"])
    # (Ψ may sit below Ψ* by the constraint tolerance the table allows, 1e-6 N.)
    assert abs(psi - psi_star) / psi_star < 1e-4
    lat = np.radians([float(row[f"lat_deg_{i}"]) for i in (1, 2, 3)])
    lon = np.radians([float(row[f"lon_deg_{i}"]) for i in (1, 2, 3)])
    n = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], 1)
    angles = np.degrees(np.arccos(np.clip(n @ n.T, -1, 1)))[np.triu_indices(3, 1)]
    assert angles.min() >= 30.0 - 1e-3  # min_separation_deg
    assert np.abs(lat).max() <= np.radians(60.0) + 1e-6  # lat_bounds_deg


def test_bilevel_needs_a_searched_layout():
    data = tomllib.loads(CONFIG.read_text())
    data["contacts"] = {"count": 3, "lat_deg": [0, 0, 0], "lon_deg": [0, 120, 240]}
    with pytest.raises(ConfigError, match=r"\[solver\] layout_search = 'bilevel': needs \[contacts\] search = true"):
        parse_config(data)
    data["solver"]["layout_search"] = "nested"
    with pytest.raises(ConfigError, match=r"layout_search = 'nested': allowed 'joint', 'bilevel'"):
        parse_config(data)
