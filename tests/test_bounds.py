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
