"""World-file parity: every bad world the companion's scenario loader refuses, ``python -m sim --world``
refuses too (exit 2, a message naming the file, the key and the fix), and both accept the good base file.

The simulator never imports the companion; only this test does, through one importlib line that names
the scenario module (change ``SCENARIO_MODULE`` if the module moves).
"""
import importlib
import os
import subprocess
import sys

import pytest
from conftest import ROOT, free_udp_ports

SCENARIO_MODULE = "companion.scenario"

BASE = """
[scenario]
name = "parity"

[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.3

[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, 2.0, 0.0]
radius_m = 0.3
slot = [2.0, 2.0, 0.5]

[[obstacle]]
name = "wall"
min = [10.0, -1.0, 0.0]
max = [11.0, 1.0, 5.0]

[formation]
start_alt_m = 2.0

[goal]
position = [20.0, 0.0, 2.0]
radius_m = 1.0
"""

# (case id, text replaced, replacement, dotted key the sim's message must name)
BAD = [
    ("start_inside_box", 'min = [10.0, -1.0, 0.0]', 'min = [-1.0, -1.0, 0.0]', "vehicle[0].start"),
    ("start_touching_box", 'min = [10.0, -1.0, 0.0]\nmax = [11.0, 1.0, 5.0]',
     'min = [0.1, -1.0, 0.0]\nmax = [11.0, 1.0, 5.0]', "vehicle[0].start"),
    ("min_above_max", 'min = [10.0, -1.0, 0.0]', 'min = [12.0, -1.0, 0.0]', "obstacle[0].max"),
    ("flat_box", 'max = [11.0, 1.0, 5.0]', 'max = [11.0, 1.0, 0.0]', "obstacle[0].max"),
    ("start_in_the_air", 'start = [0.0, 0.0, 0.0]', 'start = [0.0, 0.0, 1.5]', "vehicle[0].start"),
    ("start_below_ground", 'start = [-2.0, 2.0, 0.0]', 'start = [-2.0, 2.0, -1.0]', "vehicle[1].start"),
    ("starts_overlap", 'start = [-2.0, 2.0, 0.0]', 'start = [0.2, 0.3, 0.0]', "vehicle[1].start"),
    ("goal_inside_box", 'position = [20.0, 0.0, 2.0]', 'position = [10.5, 0.0, 2.0]', "goal.position"),
    ("start_not_3_numbers", 'start = [0.0, 0.0, 0.0]', 'start = [0.0, 0.0]', "vehicle[0].start"),
    ("start_nan", 'start = [0.0, 0.0, 0.0]', 'start = [nan, 0.0, 0.0]', "vehicle[0].start"),
    ("start_missing", 'start = [0.0, 0.0, 0.0]\n', '', "vehicle[0].start"),
    ("obstacle_min_missing", 'min = [10.0, -1.0, 0.0]\n', '', "obstacle[0].min"),
    ("obstacle_max_not_numbers", 'max = [11.0, 1.0, 5.0]', 'max = [11.0, "a", 5.0]', "obstacle[0].max"),
    ("radius_zero", 'radius_m = 0.3\n\n[[vehicle]]', 'radius_m = 0.0\n\n[[vehicle]]', "vehicle[0].radius_m"),
    ("radius_negative", 'radius_m = 0.3\nslot', 'radius_m = -0.3\nslot', "vehicle[1].radius_m"),
    ("duplicate_names", 'name = "f1"', 'name = "leader"', "vehicle[1].name"),
    ("unknown_vehicle_key", 'radius_m = 0.3\nslot', 'radius_m = 0.3\nradius = 1\nslot', "vehicle[1]"),
    ("unknown_obstacle_key", 'name = "wall"', 'name = "wall"\ncolour = "red"', "obstacle[0]"),
    ("known_to_leader_not_bool", 'name = "wall"', 'name = "wall"\nknown_to_leader = "yes"',
     "obstacle[0].known_to_leader"),
    ("obstacle_name_not_string", 'name = "wall"', 'name = 3', "obstacle[0].name"),
    ("unknown_table", '[formation]', '[wrld]\nx = 1\n\n[formation]', "wrld"),
    ("ground_alt_not_number", '[formation]', '[world]\nground_alt_m = "low"\n\n[formation]', "world.ground_alt_m"),
    ("no_vehicle", None, None, "vehicle"),
    ("moving_velocity_not_3_numbers", 'name = "wall"', 'name = "wall"\nvelocity_mps = [0.5, 0.0]',
     "obstacle[0].velocity_mps"),
    ("moving_velocity_nan", 'name = "wall"', 'name = "wall"\nvelocity_mps = [nan, 0.0, 0.0]',
     "obstacle[0].velocity_mps"),
    ("travel_without_velocity", 'name = "wall"', 'name = "wall"\ntravel_m = 4.0', "obstacle[0].travel_m"),
    ("travel_not_positive", 'name = "wall"', 'name = "wall"\nvelocity_mps = [0.0, 0.5, 0.0]\ntravel_m = 0.0',
     "obstacle[0].travel_m"),
    ("travel_not_number", 'name = "wall"', 'name = "wall"\nvelocity_mps = [0.0, 0.5, 0.0]\ntravel_m = "far"',
     "obstacle[0].travel_m"),
    ("not_toml", 'start_alt_m = 2.0', 'start_alt_m = = 2.0', "TOML"),
]


def _companion_loads():
    return importlib.import_module(SCENARIO_MODULE).loads


def _bad_text(old, new):
    if old is None:   # every [[vehicle]] table removed
        head, _, rest = BASE.partition("[[vehicle]]")
        return head + rest[rest.index("[[obstacle]]"):]
    assert old in BASE
    return BASE.replace(old, new, 1)


def _run_sim(path, timeout=60):
    port = free_udp_ports(1)[0]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "sim", "--world", str(path), "--port-base", str(port),
                           "--duration", "0.2", "--speedup", "4"], capture_output=True, text=True, check=False,
                          timeout=timeout, cwd=ROOT, env=env)


def test_both_accept_the_base_file(tmp_path):
    _companion_loads()(BASE, "base.toml", check_settings=False)
    f = tmp_path / "base.toml"
    f.write_text(BASE)
    r = _run_sim(f)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.parametrize("case, old, new, key", BAD, ids=[b[0] for b in BAD])
def test_both_refuse_each_bad_world(tmp_path, case, old, new, key):
    text = _bad_text(old, new)
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    with pytest.raises(ValueError):
        _companion_loads()(text, str(f), check_settings=False)
    r = _run_sim(f)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert str(f) in r.stderr and key in r.stderr and "fix" in r.stderr, r.stderr


MOVING = BASE.replace('name = "wall"', 'name = "wall"\nvelocity_mps = [0.0, 0.5, 0.0]\ntravel_m = 4.0', 1)


def test_both_accept_a_moving_box_and_agree_on_where_it_is(tmp_path):
    import numpy as np

    from sim.world import loads_world

    sc = _companion_loads()(MOVING, "moving.toml", check_settings=False)
    world = loads_world(MOVING, "moving.toml")
    box, sbox = sc.obstacles[0], world.obstacles[0]
    assert box.moving and sbox.moving
    for t in (0.0, 3.0, 8.0, 11.5, 17.0):   # back and forth over 4 m at 0.5 m/s (period 16 s)
        p = np.array([[10.5, 3.0, -1.0]])
        assert float(box.distance_at(p, [t])[0]) == float(sbox.distance(p, t)[0])
    assert float(np.linalg.norm(box.offset_at(8.0) - [0.0, 4.0, 0.0])) < 1e-9   # the far end
    assert float(np.linalg.norm(box.offset_at(16.0))) < 1e-9                     # back at the start
    f = tmp_path / "moving.toml"
    f.write_text(MOVING)
    r = _run_sim(f)
    assert r.returncode == 0, r.stderr[-2000:]


def test_both_start_a_moving_box_at_the_motion_start(tmp_path):
    """``[world].motion_start_s``: the simulator's box (on sim time, every simulated autopilot's time_boot)
    and the companion's box (re-based to vehicle time: boot epoch + motion_start_s) are at the same place."""
    import numpy as np

    from sim.world import loads_world

    text = "[world]\nmotion_start_s = 10.0\n" + MOVING
    sc = _companion_loads()(text, "moving.toml", check_settings=False)
    world = loads_world(text, "moving.toml")
    assert sc.motion_start_s == 10.0
    boot_epoch_unix_s = 1.8e9
    box = sc.obstacles[0].retimed(boot_epoch_unix_s + sc.motion_start_s)
    sbox = world.obstacles[0]
    p = np.array([[10.5, 3.0, -1.0]])
    for t_sim in (0.0, 10.0, 13.0, 21.5):
        assert abs(float(box.distance_at(p, [boot_epoch_unix_s + t_sim])[0]) - float(sbox.distance(p, t_sim)[0])) < 1e-6
    assert float(sbox.distance(p, 10.0)[0]) == float(sc.obstacles[0].distance(p[0]))   # at its corners then
    for bad in ("-1.0", '"soon"'):
        t = text.replace("motion_start_s = 10.0", f"motion_start_s = {bad}")
        with pytest.raises(ValueError):
            _companion_loads()(t, "moving.toml", check_settings=False)
        with pytest.raises(ValueError):
            loads_world(t, "moving.toml")
