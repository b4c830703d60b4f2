"""Smoke tests of the planner benchmark and the paper-figure tool at tiny sizes: output structure only.

No timing is asserted (the machine stalls); compute times are only checked to be measured (finite, > 0).
"""
from __future__ import annotations

import json
import math

import matplotlib.image as mpimg
import pytest

from tools import bench_planner, bench_third_order, paper_figures

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    rc = bench_planner.main(["--quick", "--repeats", "1", "--random", "1", "--json", str(out)])  # with third order
    assert rc == 0
    return json.loads(out.read_text())


def test_bench_covers_every_case_and_size(bench):
    names = [c["name"] for c in bench["cases"]]
    assert len(names) == 3 and names[1:] == ["paper line", "paper circle"]
    assert names[0].startswith("ur10 random 1")
    assert bench["sizes"] == [20] and bench["reference_n"] == 200
    for case in bench["cases"]:
        assert case["reference_error"] == ""
        assert case["reference_duration"] > 0
        assert [r["n"] for r in case["runs"]] == [20]


def test_bench_run_fields(bench):
    for case in bench["cases"]:
        ref = case["reference_duration"]
        for run in case["runs"]:
            vs, tp = run["vs"], run["toppra"]
            assert vs["ok"], vs["error"]
            assert tp["ok"], tp["error"]
            for r in (vs, tp):
                assert r["duration"] > 0 and math.isfinite(r["duration"])
                assert r["compute_time"] > 0 and len(r["compute_times"]) == 1
                assert set(r["peak_by_limit"]) == {"velocity", "acceleration", "torque"}
                assert r["peak_utilization"] == max(r["peak_by_limit"].values())
                assert r["gap"] == pytest.approx((r["duration"] - ref) / ref)
                assert r["samples"] > 2
            # same problem as the fine reference: a coarse grid may be slower, but not faster beyond noise
            # (a wrong duration formula or mismatched limits would show here); the quality targets are the
            # benchmark's business, not this smoke test's
            assert -0.005 < vs["gap"] < 1.0 and -0.005 < tp["gap"] < 1.0
            # the planner's hand-out guarantee, checked by the tool with vsgate's constraint objects
            assert vs["peak_utilization"] <= 1.001
            assert vs["iterations"] >= 0 and vs["repair_rounds"] >= 0
            assert vs["servo_duration"] >= vs["duration"] - 1e-9
            assert run["time_ratio"] == pytest.approx(vs["compute_time"] / tp["compute_time"])
            cp = run["copp"]
            if cp["ok"]:  # copp-py installed: the same problem, so the same duration as TOPP-RA within the grid
                assert cp["duration"] > 0 and run["copp_ratio"] == pytest.approx(vs["compute_time"] / cp["compute_time"])


def test_bench_summary_is_consistent(bench):
    s = bench["summary"]
    assert set(s) == {"copp_ratio_20", "time_ratio_20", "utilization_20", "failures"}
    for key in ("copp_ratio_20", "time_ratio_20", "utilization_20"):
        t = s[key]
        assert t["result"] in ("PASS", "MISS") and t["count"] == 3
        if not s["failures"]:
            assert t["result"] == ("PASS" if t["worst"] <= t["bound"] else "MISS")
    worst_util = max(r["vs"]["peak_utilization"] for c in bench["cases"] for r in c["runs"])
    assert s["utilization_20"]["worst"] == worst_util


def test_bench_third_order_part(bench):
    third = bench["third_order"]
    assert third["n"] == 20 and len(third["results"]) == 3 * len(bench_third_order.JERK_FACTORS)
    for r in third["results"]:
        assert r["duration"] >= r["second_order"] * (1 - 1e-9)  # never faster than the second-order optimum
        assert r["peak"] <= 1.001 and "jerk" in r["peak_by_limit"]
        if "copp_time" in r:  # the ratio is of the minimum times over the repeats, both sides
            assert r["ratio"] == r["compute_time"] / r["copp_time"]
    assert set(third["summary"]) == {"gap", "utilization", "ratio", "t3_over_t2"}


def test_bench_prints_pass_or_miss_per_target(capsys):
    ok = {"ok": True, "peak_utilization": 1.01, "gap": 0.0}
    out = {"sizes": [100], "reference_n": 200, "repeats": 1, "variant": "exact", "machine":
           bench_planner.machine_description(), "cases": [{"name": "x", "runs": [
               {"n": 100, "time_ratio": 0.9, "copp_ratio": 0.5, "gap_to_toppra": 1e-4, "vs": ok,
                "toppra": {"ok": True}, "copp": {"ok": True}}]}]}
    out["summary"] = bench_planner.summarize(out)
    text = bench_planner.format_summary(out)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith(("PASS", "MISS"))]
    assert len(lines) == 4
    assert lines[0].startswith("PASS")   # 0.5 <= 1.0 x COPP
    assert lines[1].startswith("MISS")   # 0.9 > 0.3 x TOPP-RA
    assert lines[2].startswith("MISS")   # 1.01 > 1.001
    assert lines[3].startswith("PASS")   # +0.01 % <= +0.02 % at N = 100


def test_paper_figures_write_pngs_and_table(tmp_path):
    rc = paper_figures.main(["--grid", "20", "--repeats", "1", "--reference-n", "200", "--out", str(tmp_path)])
    assert rc == 0
    fig_dir = tmp_path / "figures"
    expected = {f"{p}_{k}.png" for p in ("line", "circle") for k in ("velocity", "joint_acceleration",
                                                                      "joint_torque")}
    expected |= {"durations.png", "circle_sinking_iterations.png"}
    assert {p.name for p in fig_dir.iterdir()} == expected
    for name in expected:
        data = (fig_dir / name).read_bytes()
        assert data[:8] == PNG_MAGIC
        img = mpimg.imread(fig_dir / name)
        assert img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 0.01  # not a blank canvas
    md = (tmp_path / "paper-comparison.md").read_text()
    assert "across machines and languages" in md
    for number in ("0.24", "0.75", "1.71", "0.87", "1.32", "1.85"):
        assert f"| {number} s |" in md
    for name in expected:
        assert f"(figures/{name})" in md
    table = [ln for ln in md.splitlines() if ln.startswith("| CPU time for")]
    assert len(table) == 4 and all("refused" not in ln for ln in table)
    rows = [ln for ln in md.splitlines() if ln.startswith(("| line |", "| circle |"))]
    assert len(rows) == 8  # 2 paths × (VS exact, VS paper, TOPP-RA, reference)


def test_rnea_thread_diagnostic_plans_the_same_motion():
    case = bench_planner.paper_cases()[1]  # the circle: torque-limited
    default, _ = bench_planner.run_vs(bench_planner.build_case(case), 20, 1)
    single, _ = bench_planner.run_vs(bench_planner.build_case(case, rnea_threads=1), 20, 1)
    assert default.ok and single.ok
    assert single.duration == pytest.approx(default.duration, rel=1e-12)
    assert single.peak_by_limit["torque"] == pytest.approx(default.peak_by_limit["torque"], rel=1e-9)
    assert default.peak_by_limit["torque"] > 0.9  # the torque rows are what binds here
