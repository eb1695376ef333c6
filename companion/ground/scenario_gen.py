"""Seeded random scenarios nobody tuned: forests, gaps, walls with openings and turns, 3-7 vehicles.

``generate(seed)`` returns the TOML text of one scenario in the shared format (``config/scenarios``),
written as a new user would: no ``[planner]`` table (the planners' defaults), vehicles 0.35 m in radius,
followers starting on the ground under their slots, the formation hovering 3 m up. The seed picks:

- the kind (``seed % 4``): ``forest`` (4-9 boxes scattered over the leg, at least 4 m apart),
  ``gap`` (two blocks leaving an opening as wide as the formation plus 3 m), ``wall`` (a wall across the
  leg with an opening as wide as the formation plus 3 m, at a random place), ``turn`` (a 60-100 degree
  leg round a block at the corner);
- the number of vehicles (3-7) and the slots (a V of the first ``n - 1`` of ``SLOTS``);
- the leg's length (24-32 m) and the obstacles' sizes and places.

Obstacles never cover a start, a start hover or the goal (``_clear``), so every generated file loads, and
they stay ``formation_clearance_m`` horizontally clear of the leader's start and the goal: the formation
hovers there with followers up to ``max |q|`` beside the leader (in any heading), so a box nearer than the
leader's formation clearance (``Scenario.leader_defaults``: ``max |q| + radius + r_s``, plus the graph's
margin) leaves no room for the formation to start or to arrive (the leader finds no path).
Usage::

    ./scripts/gen-scenario --seed 7 --out gen7.toml     # write one scenario, then fly it:
    ./scripts/fly gen7.toml --loop sitl --out runs/gen7
    ./scripts/gen-scenario --seed 7                     # print it

    from companion.ground.scenario_gen import generate
    text = generate(7)                                  # the TOML text; companion.scenario.loads reads it

``tests/test_generated_scenarios.py`` flies them in the fast loop and ``tests/test_generated_sitl.py`` in
SITL (``companion/ground/heldout_sitl.py``); the README reports the success rates.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

#: follower slots (p behind, q right, r up), in the order formations take them
SLOTS = ((2.0, -2.0, 0.0), (2.0, 2.0, 0.0), (4.0, 0.0, 1.2), (4.0, -4.0, 0.0), (4.0, 4.0, 0.0),
         (6.0, 0.0, 0.0))
RADIUS_M = 0.35
START_ALT_M = 3.0
KINDS = ("forest", "gap", "wall", "turn")


def formation_clearance_m(slots) -> float:
    """How far boxes keep (horizontally) from the leader's start and the goal: the leader's derived
    formation clearance ``r_f`` plus its graph margin, plus 0.1 m, m."""
    from companion.core.follower import FollowerSettings
    from companion.core.leader import LeaderSettings

    q = max(abs(s[1]) for s in slots)
    return q + RADIUS_M + FollowerSettings.r_s_m + LeaderSettings.graph_margin_m + 0.1


def _box(name: str, lo, hi) -> str:
    lo = [round(float(x), 2) for x in lo]
    hi = [round(float(x), 2) for x in hi]
    return f'[[obstacle]]\nname = "{name}"\nmin = {lo}\nmax = {hi}\n'


def _clear(lo, hi, points, margin_m: float, wide=(), wide_margin_m: float = 0.0) -> bool:
    """The box ``[lo, hi]`` (config frame) stays ``margin_m`` horizontally clear of every point of
    ``points``, and every point of ``wide`` stays outside the box grown by ``wide_margin_m`` in x and y
    (as the leader's graph grows it: square corners)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    for p in points:
        d = np.maximum(np.maximum(lo[:2] - p[:2], p[:2] - hi[:2]), 0.0)
        if float(np.hypot(*d)) < margin_m:
            return False
    for p in wide:
        if float(np.max(np.maximum(lo[:2] - p[:2], p[:2] - hi[:2]))) < wide_margin_m:
            return False
    return True


def generate(seed: int) -> str:
    """TOML text of the scenario of ``seed`` (deterministic)."""
    rng = np.random.default_rng(seed)
    kind = KINDS[seed % len(KINDS)]
    n = int(rng.integers(3, 8))
    slots = SLOTS[:n - 1]
    width = 2 * max(abs(q) for _, q, _ in slots) + 2 * RADIUS_M      # across the heading, m
    length = float(rng.uniform(24.0, 32.0))
    heading = 0.0
    if kind == "turn":
        heading = math.radians(float(rng.uniform(60.0, 100.0))) * (1 if rng.random() < 0.5 else -1)
    # the leg: north for `corner` metres, then along `heading` to the goal (heading 0: straight)
    corner = length / 2 if kind == "turn" else length
    goal_xy = np.array([corner, 0.0]) + (length - corner) * np.array([math.cos(heading), math.sin(heading)])
    starts = [np.array([-p, q]) for p, q, _ in slots]
    keep_clear = [np.zeros(2), goal_xy, *starts]
    room = ([np.zeros(2), goal_xy], formation_clearance_m(slots))   # the formation at its start and goal
    boxes: list[str] = []
    if kind == "forest":
        k = int(rng.integers(4, 10))
        centres: list[np.ndarray] = []
        for _ in range(200):
            if len(centres) >= k:
                break
            c = np.array([rng.uniform(6.0, length - 5.0), rng.uniform(-7.0, 7.0)])
            half = rng.uniform(0.4, 1.0, 2)
            lo, hi = [*(c - half), 0.0], [*(c + half), float(rng.uniform(4.0, 8.0))]
            if any(np.linalg.norm(c - o) < 4.0 for o in centres) or not _clear(lo, hi, keep_clear, 3.0, *room):
                continue
            centres.append(c)
            boxes.append(_box(f"tree{len(centres)}", lo, hi))
    elif kind in ("gap", "wall"):
        x0 = float(rng.uniform(10.0, length - 8.0))
        thick = float(rng.uniform(0.5, 1.5))
        opening = width + 3.0
        centre = float(rng.uniform(-2.0, 2.0)) if kind == "wall" else 0.0
        extent = 12.0 if kind == "wall" else float(rng.uniform(3.0, 6.0))
        top = 10.0 if kind == "wall" else float(rng.uniform(5.0, 8.0))
        boxes.append(_box("left", [x0, centre - opening / 2 - extent, 0.0], [x0 + thick, centre - opening / 2, top]))
        boxes.append(_box("right", [x0, centre + opening / 2, 0.0], [x0 + thick, centre + opening / 2 + extent, top]))
    else:  # turn: a block on the inside of the corner
        side = 1.0 if heading > 0 else -1.0
        c = np.array([corner - 4.0, side * 5.0])
        half = rng.uniform(1.0, 2.0, 2)
        lo, hi = [*(c - half), 0.0], [*(c + half), float(rng.uniform(5.0, 9.0))]
        if _clear(lo, hi, keep_clear, 3.0, *room):
            boxes.append(_box("corner", lo, hi))
    lines = [f'[scenario]\nname = "gen{seed}"\ndescription = "generated: {kind}, {n} vehicles, seed {seed}"\n'
             f'scale = "random (companion/ground/scenario_gen.py)"\n']
    lines.append(f'[[vehicle]]\nname = "leader"\nrole = "leader"\nstart = [0.0, 0.0, 0.0]\nradius_m = {RADIUS_M}\n')
    for i, ((p, q, r), st) in enumerate(zip(slots, starts)):
        lines.append(f'[[vehicle]]\nname = "f{i + 1}"\nrole = "follower"\nstart = [{st[0]}, {st[1]}, 0.0]\n'
                     f'radius_m = {RADIUS_M}\nslot = [{p}, {q}, {r}]\n')
    lines.extend(boxes)
    lines.append(f"[formation]\nstart_alt_m = {START_ALT_M}\nstart_yaw_deg = 0.0\n")
    lines.append(f"[goal]\nposition = [{goal_xy[0]:.2f}, {goal_xy[1]:.2f}, {START_ALT_M}]\nradius_m = 0.5\n"
                 f"time_limit_s = 150.0\n")
    return "\n".join(lines)


def kind_of(seed: int) -> str:
    """The kind of scenario ``seed`` generates (``forest``, ``gap``, ``wall`` or ``turn``)."""
    return KINDS[seed % len(KINDS)]


def main(argv: list[str] | None = None) -> int:
    """``./scripts/gen-scenario --seed K [--out FILE]``: write (or print) the scenario of seed K.

    Exit codes: 0 written, 2 usage error (a negative seed, an output folder that does not exist)."""
    p = argparse.ArgumentParser(prog="gen-scenario", description="Write a seeded random scenario nobody tuned "
                                "(forest, gap, wall or turn by seed %% 4) as a scenario TOML file.")
    p.add_argument("--seed", type=int, required=True, help="seed (>= 0); the kind is seed %% 4: "
                   + ", ".join(f"{i} {k}" for i, k in enumerate(KINDS)))
    p.add_argument("--out", type=Path, default=None, help="file to write (default: print to stdout)")
    args = p.parse_args(argv)
    if args.seed < 0:
        print(f"gen-scenario: --seed must be >= 0, got {args.seed}", file=sys.stderr)
        return 2
    text = generate(args.seed)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = args.out
    if not out.is_absolute():
        import os

        out = Path(os.environ.get("FLY_CWD", os.getcwd())) / out
    if not out.parent.is_dir():
        print(f"gen-scenario: the folder of --out {out} does not exist; fix: create it or pick another path",
              file=sys.stderr)
        return 2
    out.write_text(text)
    print(f"wrote {out} (seed {args.seed}: {kind_of(args.seed)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
