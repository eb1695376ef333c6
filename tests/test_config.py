"""Deployment config: layering (vehicle > type > all > defaults) and file/key/fix error messages."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion import scenario
from companion.onboard.config import (Autopilot, ConfigError, LeaderLostAction, ZenohMode, fleet_configs_for_scenario,
                              load_fleet_dir, load_vehicle_config)
from companion.scenario import Role, Slot

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios" / "leader_avoidance.toml"

FLEET = f"""
[fleet]
name = "t"
[all]
scenario = "{SCEN}"
[all.stream]
rate_hz = 60.0
[types.heavy.stream]
rate_hz = 70.0
[types.heavy.limits]
tilt_max_deg = 15.0
"""

F1 = """
fleet_file = "fleet.toml"
type = "heavy"
name = "f1"
role = "follower"
home = [-2.0, -2.0, 0.0]
[mavlink]
url = "udpin:127.0.0.1:14541"
[stream]
rate_hz = 80.0
"""


@pytest.fixture
def fleet(tmp_path, monkeypatch):
    """Writes a fleet in tmp_path/x (working directory tmp_path, so messages say x/f1.toml)."""
    monkeypatch.chdir(tmp_path)
    d = tmp_path / "x"
    d.mkdir()

    def write(fleet_text=FLEET, vehicle_text=F1, name="f1"):
        (d / "fleet.toml").write_text(fleet_text)
        (d / f"{name}.toml").write_text(vehicle_text)
        return d / f"{name}.toml"

    return write


def test_sitl_demo_fleet_loads_with_ports_homes_slots_and_rendezvous():
    cfgs = load_fleet_dir(ROOT / "config" / "fleets" / "sitl_demo")
    assert list(cfgs) == ["f1", "f2", "f3", "leader"]
    sc = scenario.load(SCEN)
    for i, v in enumerate(sc.vehicles):
        c = cfgs[v.name]
        assert c.fleet == "sitl_demo" and c.role is v.role and c.slot == v.slot
        assert c.mavlink.url == f"udpin:127.0.0.1:{14540 + i}" and c.mavlink.target_system == v.sysid
        assert c.mavlink.source_component == 191 and c.mavlink.autopilot is Autopilot.PX4
        assert c.home_ned_m == tuple(v.start_ned_m)
        assert c.scenario_path == SCEN
        assert c.zenoh.multicast is False and c.zenoh.shm is False and c.zenoh.lease_ms == 1000
        assert c.stream.rate_hz >= 50 and c.timeouts.link_loss_s == 3.0
        assert c.limits.geofence is not None and c.limits.geofence.contains(c.home_ned_m)
    assert cfgs["leader"].zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert all(cfgs[f].zenoh.connect == ("tcp/127.0.0.1:7447",) for f in ("f1", "f2", "f3"))
    assert cfgs["f1"].slot == Slot(2.0, -2.0, 0.0)  # q < 0: left of the leader


def test_field_example_loads():
    cfgs = load_fleet_dir(ROOT / "config" / "fleets" / "field_example")
    assert set(cfgs) == {"leader", "f1", "f2", "f3"}
    assert cfgs["leader"].mavlink.url == "/dev/ttyAMA0" and cfgs["leader"].mavlink.baud == 921600
    assert cfgs["f2"].limits.v_xy_max_mps == 1.5 and cfgs["f1"].limits.v_xy_max_mps == 2.0
    assert cfgs["f3"].zenoh.lease_ms == 2000 and cfgs["f3"].stream.kp_xy_1ps2 == 0.8


def test_layering_precedence_vehicle_over_type_over_all_over_defaults(fleet):
    p = fleet()
    c = load_vehicle_config(p)
    assert c.stream.rate_hz == 80.0                                # vehicle
    assert math.isclose(c.limits.tilt_max_rad, math.radians(15))  # type
    assert c.timeouts.peer_stale_s == 1.0 and c.zenoh.mode is ZenohMode.PEER  # defaults
    assert c.slot == Slot(2.0, -2.0, 0.0)                          # from the scenario
    assert c.failsafe.on_leader_lost is LeaderLostAction.HOLD
    assert load_vehicle_config(fleet(vehicle_text=F1.replace("rate_hz = 80.0", ""))).stream.rate_hz == 70.0
    no_type = F1.replace("rate_hz = 80.0", "").replace('type = "heavy"', "")
    c = load_vehicle_config(fleet(vehicle_text=no_type))
    assert c.stream.rate_hz == 60.0 and c.type is None
    assert math.isclose(c.limits.tilt_max_rad, math.radians(30))
    assert load_vehicle_config(fleet(FLEET.replace("rate_hz = 60.0", ""), no_type)).stream.rate_hz == 60.0


def test_mpc_overrides_are_checked_and_layered_over_the_scenario(fleet):
    p = fleet(vehicle_text=F1 + "[mpc]\nreplan_period_s = 0.4\n[mpc.follower]\nn_elements = 3\n"
              "[mpc.follower.limits]\na_max_mps2 = 1.5\n")
    c = load_vehicle_config(p)
    sc = c.load_scenario()
    fs = c.follower_settings(sc)
    assert fs.n_elements == 3 and fs.r_fd_max_m == 2.5 and fs.limits.a_max_mps2 == 1.5  # 2.5: scenario
    assert c.replan_period_s(sc) == 0.4


def test_the_message_of_the_brief_exactly(fleet):
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(fleet(vehicle_text=F1.replace("80.0", "20")))
    assert str(e.value) == ("x/f1.toml: stream.rate_hz: 20 is below the minimum 50 Hz; "
                            "fix: set stream.rate_hz >= 50")


BAD = [
    # (id, fleet text, vehicle text, expected file, expected key, words in the message)
    ("wrong type", FLEET, F1.replace("80.0", '"fast"'), "f1", "stream.rate_hz", "finite number"),
    ("out of range in the fleet", FLEET.replace("60.0", "20.0"), F1.replace("rate_hz = 80.0", "")
     .replace('type = "heavy"', ""), "fleet", "all.stream.rate_hz", "below the minimum 50"),
    ("out of range in a type", FLEET.replace("70.0", "600.0"), F1.replace("rate_hz = 80.0", ""), "fleet",
     "types.heavy.stream.rate_hz", "above the maximum 500"),
    ("link loss outside 3-5 s", FLEET, F1 + "[timeouts]\nlink_loss_s = 10.0\n", "f1", "timeouts.link_loss_s",
     "3-5 s"),
    ("solve budget above the scenario period", FLEET, F1 + "[timeouts]\nmax_solve_s = 0.6\n", "f1",
     "timeouts.max_solve_s", "follower period 0.5"),
    ("unknown key", FLEET, F1.replace("rate_hz", "rate_hzz"), "f1", "stream.rate_hzz", "unknown key"),
    ("unknown table", FLEET, F1 + "[streem]\nrate_hz = 50\n", "f1", "streem", "unknown key"),
    ("unknown key in the fleet", FLEET.replace("[all.stream]", "[all.stream]\nkp = 1"), F1, "fleet",
     "all.stream.kp", "unknown key"),
    ("unknown planner setting", FLEET, F1 + "[mpc.follower]\nn_elementz = 3\n", "f1", "mpc.follower.n_elementz",
     "unknown setting"),
    ("missing required", FLEET, F1.replace('url = "udpin:127.0.0.1:14541"', ""), "f1", "mavlink.url", "missing"),
    ("missing home", FLEET, F1.replace("home = [-2.0, -2.0, 0.0]", ""), "f1", "home", "missing"),
    ("bad enum", FLEET, F1 + "[failsafe]\non_leader_lost = \"panic\"\n", "f1", "failsafe.on_leader_lost",
     "'hold', 'land'"),
    ("bad zenoh mode", FLEET + "[all.zenoh]\nmode = \"router\"\n", F1, "fleet", "all.zenoh.mode", "'peer'"),
    ("bad endpoint", FLEET, F1 + "[zenoh]\nconnect = [\"127.0.0.1:7447\"]\n", "f1", "zenoh.connect",
     "not a Zenoh endpoint"),
    ("table for a value", FLEET, F1.replace("[stream]\nrate_hz = 80.0", "")
     .replace('home = [-2.0, -2.0, 0.0]', 'home = [-2.0, -2.0, 0.0]\nstream = 3'), "f1", "stream",
     "expected a table"),
    ("missing fleet file", FLEET, F1.replace("fleet.toml", "nofleet.toml"), "f1", "fleet_file", "does not exist"),
    ("bad TOML in the vehicle", FLEET, F1 + "[stream\n", "f1", None, "not valid TOML"),
    ("bad TOML in the fleet", FLEET + "= 3\n", F1, "fleet", None, "not valid TOML"),
    ("unknown type", FLEET, F1.replace("heavy", "hevy"), "f1", "type", "heavy"),
    ("not in the scenario", FLEET, F1.replace('name = "f1"', 'name = "f9"'), "f1", "name", "leader, f1"),
    ("role differs from the scenario", FLEET, F1.replace('role = "follower"', 'role = "leader"'), "f1", "role",
     "is a follower"),
    ("leader with a slot", FLEET, F1.replace('name = "f1"\nrole = "follower"',
                                             'name = "leader"\nrole = "leader"\nslot = [1.0, 0.0, 0.0]'),
     "f1", "slot", "no slot"),
    ("scenario file missing", FLEET.replace(str(SCEN), "nope.toml"), F1, "fleet", "all.scenario", "does not exist"),
    ("geofence corners", FLEET + "[all.limits.geofence]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, -1.0, 1.0]\n", F1,
     "fleet", "all.limits.geofence.max", "must exceed"),
    ("client without router", FLEET, F1 + "[zenoh]\nmode = \"client\"\n", "f1", "zenoh.connect", "router"),
    ("unusable MAVLink address", FLEET, F1.replace('url = "udpin:127.0.0.1:14541"', 'url = "tcp:127.0.0.1"'),
     "f1", "mavlink.url", "serial:/dev/ttyX:BAUD"),
    ("integer expected", FLEET, F1.replace('url = "udpin:127.0.0.1:14541"',
                                           'url = "udpin:127.0.0.1:14541"\nsource_system = 1.5'), "f1",
     "mavlink.source_system", "integer"),
]


@pytest.mark.parametrize("fleet_text,vehicle_text,where,key,words", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_values_name_the_file_key_and_fix(fleet, fleet_text, vehicle_text, where, key, words):
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(fleet(fleet_text, vehicle_text))
    msg = str(e.value)
    shown = "x/f1.toml" if where == "f1" else "x/fleet.toml"
    assert msg.startswith(f"{shown}: " + (f"{key}: " if key else "")), msg
    assert words in msg and "fix: " in msg, msg


def test_missing_vehicle_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such vehicle file"):
        load_vehicle_config(tmp_path / "absent.toml")


def test_fleet_configs_for_scenario_writes_loadable_sitl_files(tmp_path):
    sc = scenario.load(SCEN)
    paths = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=15000,
                                       zenoh_endpoint="tcp/127.0.0.1:17447", lease_ms=500)
    assert list(paths) == [v.name for v in sc.vehicles]
    for i, v in enumerate(sc.vehicles):
        c = load_vehicle_config(paths[v.name])
        assert c.name == v.name and c.role is v.role and c.slot == v.slot
        assert c.mavlink.url == f"udpin:127.0.0.1:{15000 + i}"
        assert c.mavlink.source_system == c.mavlink.target_system == v.sysid
        assert c.home_ned_m == tuple(v.start_ned_m)
        assert c.zenoh.lease_ms == 500 and not c.zenoh.multicast and not c.zenoh.shm
        if i == 0:
            assert c.zenoh.listen == ("tcp/127.0.0.1:17447",) and c.zenoh.connect == ()
        else:
            assert c.zenoh.connect == ("tcp/127.0.0.1:17447",)
        assert c.logging.run_dir == (tmp_path / "fleet" / "logs" / v.name).resolve()
        assert c.role is (Role.LEADER if i == 0 else Role.FOLLOWER)


def test_startup_waits_are_per_autopilot_and_derived_between_roles(tmp_path):
    """The leader waits longer than a follower needs to get ready; a hovering follower waits longer than
    the leader's whole start-up plus its wait (equal 90 s waits made one failure cascade)."""
    from companion.onboard.config import Autopilot, StartupConfig

    for ap in Autopilot:
        b = StartupConfig().budgets(ap)
        assert b.leader_wait_s > b.vehicle_startup_s
        assert b.follower_wait_s > b.vehicle_startup_s + b.leader_wait_s
    px4, ardu = StartupConfig().budgets(Autopilot.PX4), StartupConfig().budgets(Autopilot.ARDUPILOT)
    assert ardu.autopilot_ready_timeout_s > px4.autopilot_ready_timeout_s >= 30.0   # ArduPilot: ~42 s to a position
    assert ardu.arm_timeout_s > px4.arm_timeout_s


def test_a_leader_wait_shorter_than_a_followers_budget_is_refused(tmp_path):
    from companion.onboard.config import ConfigError, load_vehicle_config

    fleet = tmp_path / "fleet.toml"
    fleet.write_text(FLEET + "[all.startup]\nleader_wait_s = 30.0\n")
    (tmp_path / "f1.toml").write_text(F1)
    with pytest.raises(ConfigError, match=r"startup.leader_wait_s.*follower's start-up budget.*fix: set"):
        load_vehicle_config(tmp_path / "f1.toml")
    fleet.write_text(FLEET + "[all.failsafe]\noffboard_loss_actions = [\"rtl\"]\n")
    with pytest.raises(ConfigError, match=r"offboard_loss_actions.*land, hold, return"):
        load_vehicle_config(tmp_path / "f1.toml")
