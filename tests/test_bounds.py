"""The repeated-runs statistics behind the scenarios' ``[expect]`` bounds (companion/ground/bounds.py)."""
from __future__ import annotations

import json

import pytest

from companion.ground import bounds


def test_bound_is_worst_times_margin_rounded_up_to_the_step():
    assert bounds.derived_bound(0.81) == pytest.approx(1.0)      # 0.972 -> 1.00
    assert bounds.derived_bound(0.25) == pytest.approx(0.3)      # exactly 0.30 stays 0.30
    assert bounds.derived_bound(3.69) == pytest.approx(4.45)     # 4.428 -> 4.45
    assert bounds.derived_bound(1.0, margin=1.5, step_m=0.1) == pytest.approx(1.5)


def test_summary_takes_worst_and_median_of_each_metric(tmp_path):
    runs = [{"formation_error_rms_m": r, "formation_error_max_m": 4 * r, "min_separation_m": 1.0 - r,
             "min_obstacle_clearance_m": 0.5, "all_reached_goal": r < 0.3, "collisions": []}
            for r in (0.1, 0.2, 0.4)]
    s = bounds.summarise(runs)
    assert s["n"] == 3 and s["all_reached_goal"] == 2 and s["collisions"] == 0
    assert s["formation_error_rms_m"] == {"worst": 0.4, "median": 0.2, "bound": pytest.approx(0.5)}
    assert s["formation_error_max_m"]["worst"] == pytest.approx(1.6)
    assert s["min_separation_m"]["worst"] == pytest.approx(0.6)          # the smallest gap is the worst
    assert "bound" not in s["min_separation_m"]
    # collect: DIR/<scenario>/<loop>-<i>/metrics.json
    for i, r in enumerate(runs):
        d = tmp_path / "demo" / f"sitl-{i}"
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps(r))
    (tmp_path / "demo" / "fast-0").mkdir()
    (tmp_path / "demo" / "fast-0" / "metrics.json").write_text(json.dumps(runs[0]))
    got = bounds.collect(tmp_path)
    assert sorted(got["demo"]) == ["fast", "sitl"] and len(got["demo"]["sitl"]) == 3


def test_failed_runs_are_reported_apart_and_the_margin_comes_from_the_worst_gap():
    good = {"formation_error_rms_m": 0.2, "formation_error_max_m": 0.8, "follower_surface_gap_m": 0.15,
            "companion_exit_codes": {"leader": 0, "f1": 0}, "all_reached_goal": True, "collisions": []}
    stalled = dict(good, formation_error_rms_m=3.0, follower_surface_gap_m=-1.0, outcome="time_limit",
                   companion_exit_codes={"leader": 1, "f1": 1})
    s = bounds.summarise([good, stalled], r_a_m=0.25)
    assert s["n"] == 2 and s["n_valid"] == 1
    assert s["invalid"] == [{"outcome": "time_limit", "exit_codes": {"leader": 1, "f1": 1}}]
    assert s["formation_error_rms_m"]["worst"] == 0.2
    # shortfall 0.10 m below r_a, x 1.2 = 0.12, rounded up to 0.15
    assert s["follower_surface_gap_m"]["surface_margin_m"] == pytest.approx(0.15)
    assert bounds.derived_surface_margin(0.5, 0.25) == bounds.MIN_SURFACE_MARGIN_M
    assert bounds.derived_surface_margin(0.02, 0.25) == 0.25     # capped: the bound never allows contact


def test_expect_section_is_a_valid_expect_table_with_the_measurements_as_comments():
    import tomllib

    from companion.scenario import loads

    s = bounds.summarise([{"formation_error_rms_m": 0.3, "formation_error_max_m": 1.0,
                           "follower_surface_gap_m": 0.2, "all_reached_goal": True, "collisions": []}], 0.25)
    text = bounds.expect_section("x", {"fast": s, "sitl": s}, {"commit": "abc1234", "started_utc": "2026-12-15 05:46"},
                                 {"leader_enters_unseen": True})
    doc = tomllib.loads(text)["expect"]
    assert doc["formation_error_rms_max_m"] == pytest.approx(0.4) and doc["leader_enters_unseen"] is True
    assert doc["sitl"]["surface_margin_m"] == pytest.approx(0.1)
    assert "# 0.30 / 0.30 m" in text and "commit abc1234" in text
    from tests.test_scenario import GOOD
    sc = loads(GOOD + text, "x.toml", check_settings=False)
    assert sc.expect_for("sitl").formation_error_max_max_m == pytest.approx(1.2)


def test_an_assembled_series_names_the_commit_of_each_scenario_and_loop():
    meta = {"commit": "aaa1111", "commit_by": {"x/sitl": "bbb2222"}}
    assert bounds.run_commit(meta, "x", "sitl") == "bbb2222"
    assert bounds.run_commit(meta, "x", "fast") == "aaa1111" and bounds.run_commit({}, "x", "fast") == "unknown"
