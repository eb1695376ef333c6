"""How far a vehicle strays from its last plan once its companion dies: the measurement behind
``companion.core.lost.LostLimits.a_dev_mps2`` (docs/ARCHITECTURE.md, "Lost vehicles: measured deviation").

It flies the SITL test formation (``tests/data/sitl_trio.toml``) with the leader's companion killed
(SIGKILL) at ``--kill-s`` flight seconds, once per autopilot personality of the project simulator, and
compares the simulator's ground truth of the leader after its last message with its last published plan:

- ``dev0_m``: the deviation when it was last heard (its tracking error then);
- ``dev_keep_m``: the largest deviation from the plan until its failsafe engages (``keep_s`` later);
- ``dev_setpoint_keep_m`` and ``a_dev_fit_mps2``: the largest distance, until the failsafe engages, from
  where it would be keeping the setpoint it was flying (its position and velocity then, with the
  acceleration its setpoint layer last commanded, ``lost.last_command_mps2``: the model of ``lost_region``), and the smallest ``a`` with that distance
  ``<= 0.5 a t^2`` (what ``a_dev_mps2`` must cover);
- ``dev_at_s_m``: the deviation 0.5 ... 4 s after it was last heard (after the failsafe engages it
  brakes away from the plan, which flies on: that growth is the failsafe's, covered by the braking
  term of the region, not by ``a_dev``);
- ``plan_trusted``: its error then was within ``plan_tracking_m`` (the region uses that model only then;
  otherwise the speed-limit box);
- ``outside_region_m``: how far the true position ever was outside the region the formation step
  predicted for it (``lost_region`` with the published loss action and the default ``LostLimits``),
  over ``--watch-s`` seconds (0: always inside).

Usage::

    ./scripts/lostdev [--autopilot px4 ardupilot] [--kill-s 4] [--px4-sih BUILD_DIR] [--out FILE.json]

Prints one row per flight and writes the rows as JSON. Real time: about a minute per flight.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "tests" / "data" / "sitl_trio.toml"


def deviation_row(run, leader: str, lim, watch_s: float) -> dict:
    """The measurements of one flight (see the module docstring) from a ``sitl.SitlRun``."""
    from companion.core.lost import LossAction, LossBehaviour, PeerMode, last_command_mps2, lost_region
    from companion.onboard.events import traj_from_b64

    ev = run.events[leader]
    epoch = next(e for evs in run.events.values() for e in evs if e["ev"] == "clock")["boot_epoch_unix_s"]
    plans = [e for e in ev if e["ev"] == "plan"]
    if not plans:
        raise RuntimeError("the leader published no plan before it was killed")
    plan = traj_from_b64(plans[-1]["traj"])
    t_seen_v = max(e["t_v"] for e in ev if e.get("t_v") is not None and e["t_v"] > 1e6)
    beh = next((e for e in ev if e["ev"] == "loss_behaviour"), None)
    action = LossAction(beh["action"]) if beh else LossAction.UNKNOWN
    track = np.asarray(run.truth["track"], float)
    names = [c[:-2] for c in run.truth["track_columns"][1::3]]
    k = names.index(leader)
    t_v = track[:, 0] + epoch
    pos = track[:, 1 + 3 * k: 4 + 3 * k]
    after = t_v >= t_seen_v
    if not np.any(after):
        raise RuntimeError("the ground truth ends before the leader was last heard")
    tv, p = t_v[after], pos[after]
    tau = tv - tv[0]
    dev = np.linalg.norm(p - plan.sample_many(tv)[0], axis=1)   # from the plan (for information)
    vel = np.gradient(p, tv, axis=0)
    acc = last_command_mps2(plan.sample(float(tv[0])), p[0], vel[0], lim)   # the setpoint it was flying
    kept = p[0] + vel[0] * tau[:, None] + 0.5 * acc * tau[:, None] ** 2
    dev_sp = np.linalg.norm(p - kept, axis=1)                         # from that setpoint, kept
    keep = tau <= lim.keep_s
    late = keep & (tau >= 0.3)
    a_fit = float(np.max(2.0 * np.maximum(dev_sp[late] - dev_sp[0], 0.0) / tau[late] ** 2)) if np.any(late) else 0.0
    outside = 0.0
    p_seen, v_seen = p[0], vel[0]
    loss = LossBehaviour(action) if action is not LossAction.RETURN else LossBehaviour()
    for j in np.nonzero(tau <= watch_s)[0][::5]:
        boxes = lost_region(p_seen, v_seen, float(tau[j]), PeerMode.OFFBOARD, loss, lim, plan=plan,
                            t_seen_s=float(tv[0]))
        d = min(float(b.distance(p[j][None, :])[0]) for b in boxes)
        outside = max(outside, d)
    profile = {f"{x:g}": round(float(np.interp(x, tau, dev)), 3) for x in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0)
               if x <= tau[-1]}
    return {"action": action.value, "dev0_m": round(float(dev[0]), 3), "dev_setpoint_keep_m": round(float(dev_sp[keep].max()), 3),
            "dev_at_s_m": profile, "plan_trusted": bool(dev[0] <= lim.plan_tracking_m),
            "dev_keep_m": round(float(dev[keep].max()), 3), "a_dev_fit_mps2": round(a_fit, 3),
            "outside_region_m": round(outside, 3), "speed_seen_mps": round(float(np.linalg.norm(v_seen)), 2)}


def main(argv=None) -> int:
    from companion import scenario
    from companion.core.lost import LostLimits
    from companion.ground import sitl

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--autopilot", nargs="+", default=["px4", "ardupilot"], choices=["px4", "ardupilot"])
    ap.add_argument("--kill-s", type=float, default=4.0, help="flight time of the kill, s (default 4)")
    ap.add_argument("--watch-s", type=float, default=6.0, help="how long the region is checked, s (default 6)")
    ap.add_argument("--px4-sih", type=Path, default=None, metavar="DIR",
                    help="also fly one real PX4 SIH build (companion/ground/real_sitl.py: .../build/px4_sitl_sih)")
    ap.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    a = ap.parse_args(argv)
    if not a.kill_s > 0 or not a.watch_s > 0:
        print("lostdev: --kill-s and --watch-s must be > 0", file=sys.stderr)
        return 2
    sc = scenario.load(SCENARIO)
    lim = LostLimits(ground_z_ned_m=sc.ground_z_ned_m)
    rows = []
    print(f"{'autopilot':10} {'action':7} {'v_seen':>6} {'dev0':>6} {'dev@keep':>8} {'sp_keep':>7} {'a_fit':>6} {'outside':>7}  deviation at s after")
    flights = [(n, sitl.SitlSettings(autopilot=n, kill_at_flight_s=((sc.leader.name, a.kill_s),))) for n in a.autopilot]
    if a.px4_sih is not None:
        from companion.ground import real_sitl

        try:
            launcher = real_sitl.launcher_for("px4-sitl", a.px4_sih)
        except real_sitl.LoopUnavailable as exc:
            print(f"lostdev: --px4-sih: {exc}", file=sys.stderr)
            return 2
        flights.append(("px4-sih", sitl.SitlSettings(launcher=launcher, kill_at_flight_s=((sc.leader.name, a.kill_s),))))
    for ap_name, settings in flights:
        with tempfile.TemporaryDirectory(prefix="lostdev-") as tmp:
            run = sitl.run(sc, Path(tmp), settings)
            row = {"autopilot": ap_name, **deviation_row(run, sc.leader.name, lim, a.watch_s)}
        rows.append(row)
        print(f"{ap_name:10} {row['action']:7} {row['speed_seen_mps']:6.2f} {row['dev0_m']:6.3f} "
              f"{row['dev_keep_m']:8.3f} {row['dev_setpoint_keep_m']:7.3f} {row['a_dev_fit_mps2']:6.3f} {row['outside_region_m']:7.3f}  "
              f"{row['dev_at_s_m']}", flush=True)
    doc = {"scenario": sc.name, "kill_s": a.kill_s, "keep_s": lim.keep_s, "a_dev_mps2": lim.a_dev_mps2,
           "plan_tracking_m": lim.plan_tracking_m, "rows": rows}
    if a.out is not None:
        a.out.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
