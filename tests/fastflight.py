"""Fly a scenario in the fast loop and read its metrics: the helper the flight tests share.

Usage::

    from fastflight import fly_fast, assert_followers_keep_clearance

    f = fly_fast("leader_avoidance")                 # a name from config/scenarios/ or a loaded Scenario
    f = fly_fast(loads(TEXT, "x.toml"), record_dt_s=0.1, land=True)   # keyword arguments: FastLoopSettings
    assert f.outcome is LoopOutcome.REACHED, f.metrics["final_slot_error_m"]
    assert_followers_keep_clearance(f)

The flight is ``companion.ground.fastloop.run`` (the formation step the service flies, with the planners
alone) and the metrics are ``companion.ground.report.compute_metrics`` of its record, exactly what
``./scripts/fly --loop fast`` writes to ``metrics.json``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from companion.ground.fastloop import FastLoopSettings, FlightRecord, LoopOutcome, run
from companion.ground.report import compute_metrics
from companion.scenario import Scenario, load

#: What a follower's recorded surface gap may fall short of its ``r_a`` by: the record is sampled
#: (``record_dt_s``) while the MPC holds ``r_a`` on its own, finer grid, m.
SAMPLING_SLACK_M = 0.05


@dataclass(frozen=True)
class FastFlight:
    """One fast-loop flight: the scenario flown, its record and its metrics."""

    scenario: Scenario
    record: FlightRecord
    metrics: dict[str, Any]

    @property
    def outcome(self) -> LoopOutcome:
        return self.record.outcome


def fly_fast(scenario: str | Scenario, progress: Callable | None = None, **settings: Any) -> FastFlight:
    """Fly ``scenario`` (a name from ``config/scenarios/`` or a ``Scenario``) in the fast loop.

    Parameters
    ----------
    scenario : str or Scenario
    progress : callable, optional
        Passed to ``fastloop.run`` (called with a ``Progress`` at every step).
    **settings
        ``FastLoopSettings`` fields (default: the settings ``fly --loop fast`` uses).
    """
    sc = load(scenario) if isinstance(scenario, str) else scenario
    rec = run(sc, FastLoopSettings(**settings), progress=progress)
    return FastFlight(sc, rec, compute_metrics(rec))


def assert_followers_keep_clearance(flight: FastFlight, slack_m: float = SAMPLING_SLACK_M,
                                    measured: bool = False) -> None:
    """Every follower kept the clearance it plans with from every box (surface to surface, ``r_a`` of
    the scenario's follower settings, less ``slack_m`` for the sampling). A follower without a recorded
    distance (no box in the scenario) passes unless ``measured`` demands one for every follower."""
    r_a = flight.scenario.follower_settings().r_a_m
    dist = flight.metrics["obstacle_centre_distance_by_vehicle_m"]
    for v in flight.scenario.followers:
        d = dist[v.name]
        assert d is not None or not measured, (v.name, "no distance to any box recorded")
        assert d is None or d - v.radius_m >= r_a - slack_m, (v.name, d, v.radius_m, r_a)
