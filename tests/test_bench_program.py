"""Smoke test of tools/bench_program.py at small grids: its output and the targets that are not timing."""
from __future__ import annotations

import json

import pytest

from tools import bench_program


@pytest.fixture(scope="module")
def numbers(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "program.json"
    assert bench_program.main(["--quick", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_pick_and_place_numbers(numbers):
    pp = numbers["pick_and_place"]
    assert len(pp["moves"]) == 6 and len(pp["blends"]) == 3
    assert 0 < pp["ratio"] < 1  # blending shortens the cycle
    assert pp["peak_blended"] <= 1.001 and pp["peak_stopped"] <= 1.001
    assert all(0.5 < e <= 1.0 for e in pp["blend_excursion"])


def test_planning_cost_numbers(numbers):
    pc = numbers["planning"]
    assert pc["moves"] == 20 and pc["grid_points"] > 20 * pc["grid_per_move"]
    assert pc["duration_program"] == pytest.approx(pc["duration_one_by_one"], rel=1e-9)
    assert pc["duration_blended"] < pc["duration_program"]
    assert pc["compute_program"] > 0 and pc["compute_one_by_one"] > 0
