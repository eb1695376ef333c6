"""Deployment config: layering (vehicle > type > all > defaults) and file/key/fix error messages."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from tests.conftest import field_example_with_keys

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


def _field_example_with_keys(tmp_path) -> Path:
    return field_example_with_keys(tmp_path)


def test_field_example_loads(tmp_path):
    d = _field_example_with_keys(tmp_path)
    cfgs = load_fleet_dir(d)
    for c in cfgs.values():   # a secured fleet: signed MAVLink, nothing listening on every interface
        assert c.mavlink.signing_key_file == (d / "keys" / f"{c.mavlink.target_system}.key").resolve()
        assert c.mavlink.require_signing and "0.0.0.0" not in c.mavlink.url
    assert cfgs["f1"].mavlink.autopilot_endpoint == ("10.41.10.2", 14580)


def test_field_example_is_a_secured_fleet_that_loads_once_its_certificates_are_issued(tmp_path):
    """As the README says: without its certificates a field vehicle refuses to start; with the ones the
    fleet file's comment issues, every vehicle loads with mutual TLS and access control."""
    import shutil

    from companion.ground.certs import main as certs_main

    shutil.copytree(ROOT / "config" / "scenarios", tmp_path / "config" / "scenarios")
    d = tmp_path / "config" / "fleets" / "field_example"
    shutil.copytree(ROOT / "config" / "fleets" / "field_example", d, ignore=shutil.ignore_patterns("certs", "keys"))
    from mavsign import write_key
    (d / "keys").mkdir(mode=0o700)
    for sysid in (1, 2, 3, 4):                    # the MAVLink keys are provisioned: only the certificates lack
        write_key(d / "keys" / f"{sysid}.key")
    with pytest.raises(ConfigError, match=r"fleet.toml: all.zenoh.tls_ca: .*certs/ca.pem does not exist; fix: .*certs"):
        load_vehicle_config(d / "leader.toml")
    assert certs_main(["--out", str(d / "certs"), "--fleet", "field_demo", "--vehicles", "leader,f1,f2,f3",
                       "--monitor", "--host", "leader=10.42.0.11", "--host", "f1=10.42.0.12"]) == 0
    cfgs = load_fleet_dir(d)
    assert all(c.zenoh.tls and c.zenoh.access_control and c.zenoh.readers == ("monitor",) for c in cfgs.values())
    assert all(e.startswith("tls/") for c in cfgs.values() for e in c.zenoh.listen + c.zenoh.connect)
    assert cfgs["f1"].zenoh.tls_key == d / "certs" / "f1.key"
    assert set(cfgs) == {"leader", "f1", "f2", "f3"}
    assert cfgs["leader"].mavlink.url == "/dev/ttyAMA0" and cfgs["leader"].mavlink.baud == 921600
    assert cfgs["f2"].limits.v_xy_max_mps == 1.5 and cfgs["f1"].limits.v_xy_max_mps == 2.0
    assert cfgs["f3"].zenoh.lease_ms == 2000 and cfgs["f3"].stream.kp_xy_1ps2 == 0.8
    # every planner fits its vehicle's hard limits (f2's lower speed limit included)
    for c in cfgs.values():
        sc = c.load_scenario()
        st = c.leader_settings(sc) if c.role is Role.LEADER else c.follower_settings(sc)
        assert st.v_tau_max_mps <= c.limits.v_xy_max_mps
        assert st.v_nu_max_mps <= min(c.limits.v_up_max_mps, c.limits.v_down_max_mps)
        assert st.omega_max_radps <= c.limits.yaw_rate_max_radps
    assert cfgs["f2"].follower_settings(cfgs["f2"].load_scenario()).v_tau_max_mps == 1.5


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


def test_lost_overrides_reach_the_lost_peer_model_and_speeds_stay_the_limits(fleet):
    from companion.onboard import safety

    c = load_vehicle_config(fleet(vehicle_text=F1 + "[limits]\nv_xy_max_mps = 2.5\n[lost]\nkeep_s = 2.5\n"
                                  "a_max_mps2 = 1.5\n"))
    assert dict(c.lost) == {"keep_s": 2.5, "a_max_mps2": 1.5}
    sc = c.load_scenario()
    lost = safety.step_config(sc.goal.pos_ned_m, 0.5, c.timeouts, c.failsafe, c.limits, 1.0,
                              lost_overrides=c.lost).lost
    assert (lost.keep_s, lost.a_max_mps2, lost.v_xy_max_mps, lost.ground_z_ned_m) == (2.5, 1.5, 2.5, -1.0)
    assert load_vehicle_config(fleet()).lost == {}


def test_a_config_error_message_exactly(fleet):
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
    ("lost peer speed set in [lost]", FLEET, F1 + "[lost]\nv_xy_max_mps = 2.0\n", "f1", "lost.v_xy_max_mps",
     "[limits] v_xy_max_mps"),
    ("unknown [lost] key", FLEET, F1 + "[lost]\nkeep_z = 1.0\n", "f1", "lost.keep_z", "unknown setting"),
    ("bad [lost] value", FLEET, F1 + "[lost]\nkeep_s = -1.0\n", "f1", "lost", "keep_s"),
    ("missing required", FLEET, F1.replace('url = "udpin:127.0.0.1:14541"', ""), "f1", "mavlink.url", "missing"),
    ("missing home", FLEET, F1.replace("home = [-2.0, -2.0, 0.0]", ""), "f1", "home", "missing"),
    ("bad enum", FLEET, F1 + "[failsafe]\non_leader_lost = \"panic\"\n", "f1", "failsafe.on_leader_lost",
     "'hold', 'land'"),
    ("bad zenoh mode", FLEET + "[all.zenoh]\nmode = \"router\"\n", F1, "fleet", "all.zenoh.mode", "'peer'"),
    ("bad endpoint", FLEET, F1 + "[zenoh]\nconnect = [\"127.0.0.1:7447\"]\n", "f1", "zenoh.connect",
     "not <protocol>/<address>"),
    ("endpoint without a port", FLEET, F1 + "[zenoh]\nconnect = [\"tcp/notanip\"]\n", "f1", "zenoh.connect",
     "expected tcp/<host>:<port>"),
    ("endpoint port out of range", FLEET, F1 + "[zenoh]\nlisten = [\"tcp/127.0.0.1:99999\"]\n", "f1",
     "zenoh.listen", "port 99999 is outside 0-65535"),
    ("connect to port 0", FLEET, F1 + "[zenoh]\nconnect = [\"tcp/127.0.0.1:0\"]\n", "f1", "zenoh.connect",
     "outside 1-65535"),
    ("bad IPv4 endpoint", FLEET + "[all.zenoh]\nconnect = [\"udp/999.1.1.1:7447\"]\n", F1, "fleet",
     "all.zenoh.connect", "not an IPv4 address"),
    ("unknown endpoint protocol", FLEET, F1 + "[zenoh]\nconnect = [\"carrier-pigeon/a:1\"]\n", "f1",
     "zenoh.connect", "unknown protocol 'carrier-pigeon'"),
    ("tls endpoint without certificates", FLEET, F1 + "[zenoh]\nlisten = [\"tls/127.0.0.1:7447\"]\n", "f1",
     "zenoh.listen", "no certificates are configured"),
    ("access control without TLS", FLEET + "[all.zenoh]\naccess_control = true\n", F1, "fleet",
     "all.zenoh.access_control", "TLS certificates"),
    ("only part of the TLS files", FLEET, F1 + "[zenoh]\ntls_ca = \"ca.pem\"\n", "f1", "zenoh.tls_cert",
     "needs tls_ca, tls_cert and tls_key"),
    ("bad replay window", FLEET, F1 + "[zenoh]\nmax_future_s = 0.0\n", "f1", "zenoh.max_future_s", "minimum"),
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
    ("MAVLink host not an address", FLEET, F1.replace("udpin:127.0.0.1:14541", "udpin:999.1.1.1:14540"), "f1",
     "mavlink.url", "not a valid IPv4 address"),
    ("MAVLink host unresolvable", FLEET, F1.replace("udpin:127.0.0.1:14541", "udpout:no-such-host.invalid:14540"),
     "f1", "mavlink.url", "does not resolve"),
    ("MAVLink port too big", FLEET, F1.replace("udpin:127.0.0.1:14541", "udpin:127.0.0.1:99999"), "f1",
     "mavlink.url", "not a MAVLink address"),
    ("MAVLink port 0", FLEET, F1.replace("udpin:127.0.0.1:14541", "udpin:127.0.0.1:0"), "f1",
     "mavlink.url", "port 0 is not 1..65535"),
    ("listening on every interface unpinned", FLEET, F1.replace("udpin:127.0.0.1:14541", "udpin:0.0.0.0:14541"),
     "f1", "mavlink.url", "listens on every interface"),
    ("bad autopilot endpoint", FLEET, F1.replace("[stream]", 'autopilot_endpoint = "10.0.0.999:14580"\n[stream]'),
     "f1", "mavlink.autopilot_endpoint", "not a valid IPv4"),
    ("missing signing key", FLEET, F1.replace("[stream]", 'signing_key_file = "nokey.key"\n[stream]'),
     "f1", "mavlink.signing_key_file", "python -m mavsign create"),
    ("require_signing without a key", FLEET, F1.replace("[stream]", "require_signing = true\n[stream]"),
     "f1", "mavlink.require_signing", "set signing_key_file"),
    ("plan heartbeat not below leader_lost_s", FLEET, F1 + "[timeouts]\nplan_heartbeat_s = 1.5\n", "f1",
     "timeouts.plan_heartbeat_s", "set timeouts.plan_heartbeat_s below both"),
    ("link loss maximum below link_loss_s", FLEET, F1 + "[timeouts]\nlink_loss_max_s = 2.0\n", "f1",
     "timeouts.link_loss_max_s", "between link_loss_s and 10"),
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


# -- planner settings above the hard [limits] are refused at load ------------------------------------------
def test_field_example_f2_without_its_speed_override_is_refused(tmp_path, monkeypatch):
    """The example's f2 allows 1.5 m/s while its mission plans followers at 2.0 m/s."""
    d = field_example_with_keys(tmp_path)
    f2 = (d / "f2.toml").read_text()
    assert "v_tau_max_mps = 1.5" in f2
    (d / "f2.toml").write_text(f2.replace("v_tau_max_mps = 1.5", ""))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(d / "f2.toml")
    msg = str(e.value)
    assert msg.split(": ")[0].endswith("formation_keeping.toml"), msg
    assert (": planner.follower.v_tau_max_mps: the follower planner may plan 2 m/s, above the hard limit "
            "limits.v_xy_max_mps = 1.5 m/s in config/fleets/field_example/f2.toml") in msg, msg
    assert "fix: add [mpc.follower] v_tau_max_mps = 1.5 to config/fleets/field_example/f2.toml" in msg, msg
    load_vehicle_config(d / "f1.toml")                        # 2.0 m/s fits the others' 2.0 m/s


LIMITS_BAD = [
    # (id, fleet text, vehicle text, file, key, words)
    ("speed, scenario value, vehicle limit", FLEET, F1 + "[limits]\nv_xy_max_mps = 1.8\n", "scenario",
     "planner.follower.v_tau_max_mps", "limits.v_xy_max_mps = 1.8 m/s in x/f1.toml"),
    ("speed, config override", FLEET, F1 + "[mpc.follower]\nv_tau_max_mps = 3.5\n", "f1",
     "mpc.follower.v_tau_max_mps", "limits.v_xy_max_mps = 3 m/s (the built-in default)"),
    ("climb", FLEET, F1 + "[limits]\nv_up_max_mps = 0.5\n", "f1", "mpc.follower.v_nu_max_mps", "limits.v_up_max_mps = 0.5"),
    ("descent, type limit", FLEET + "v_down_max_mps = 0.6\n", F1, "f1", "mpc.follower.v_nu_max_mps",
     "add [types.heavy.mpc.follower] v_nu_max_mps = 0.6 to x/fleet.toml"),
    ("yaw rate, all limit", FLEET + "[all.limits]\nyaw_rate_max_degps = 45.0\n", F1, "f1",
     "mpc.follower.omega_max_radps", "limits.yaw_rate_max_degps = 45 deg/s"),
    ("yaw rate, fleet override", FLEET + "[all.mpc.follower]\nomega_max_radps = 1.7\n", F1, "fleet",
     "all.mpc.follower.omega_max_radps", "set all.mpc.follower.omega_max_radps <= 1.57 in x/fleet.toml"),
]


@pytest.mark.parametrize("fleet_text,vehicle_text,where,key,words", [b[1:] for b in LIMITS_BAD],
                         ids=[b[0] for b in LIMITS_BAD])
def test_planner_settings_above_the_limits_are_refused(fleet, fleet_text, vehicle_text, where, key, words):
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(fleet(fleet_text, vehicle_text))
    msg = str(e.value)
    shown = {"f1": "x/f1.toml", "fleet": "x/fleet.toml", "scenario": str(SCEN)}[where]
    assert msg.startswith(f"{shown}: {key}: "), msg
    assert words in msg and "fix: " in msg, msg


def test_a_planner_within_the_limits_loads(fleet):
    """Lowering the planner to the limit (the fix the message gives) is accepted."""
    c = load_vehicle_config(fleet(vehicle_text=F1 + "[limits]\nv_xy_max_mps = 1.8\n[mpc.follower]\n"
                                  "v_tau_max_mps = 1.8\n"))
    assert c.follower_settings(c.load_scenario()).v_tau_max_mps == 1.8


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "config" / "scenarios").glob("*.toml")))
def test_generated_sitl_fleets_fit_the_default_limits(tmp_path, name):
    sc = scenario.load(ROOT / "config" / "scenarios" / f"{name}.toml")
    paths = fleet_configs_for_scenario(sc, tmp_path / "fleet").values()
    for p in paths:
        load_vehicle_config(p)


def test_signing_key_file_is_checked_for_size_and_permissions(fleet):
    import os
    p = fleet(vehicle_text=F1.replace("[stream]", 'signing_key_file = "v.key"\n[stream]'))
    key = p.parent / "v.key"
    key.write_text("00" * 20)
    os.chmod(key, 0o600)
    with pytest.raises(ConfigError, match=r"x/f1.toml: mavlink.signing_key_file: .*not a 32-byte key"):
        load_vehicle_config(p)
    key.write_text("ab" * 32 + "\n")
    os.chmod(key, 0o644)
    with pytest.raises(ConfigError, match=r"mavlink.signing_key_file: .*group/others.*fix: chmod 600"):
        load_vehicle_config(p)
    os.chmod(key, 0o600)
    c = load_vehicle_config(p)
    assert c.mavlink.signing_key_file == key.resolve() and c.mavlink.require_signing


def test_a_bad_mavlink_host_exits_2_with_one_line_and_no_traceback(fleet):
    import subprocess
    import sys
    p = fleet(vehicle_text=F1.replace("udpin:127.0.0.1:14541", "udpin:999.1.1.1:14540"))
    r = subprocess.run([sys.executable, "-m", "companion", "--config", str(p)], capture_output=True, text=True,
                       timeout=60, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "mavlink.url" in r.stderr and "fix:" in r.stderr
    assert "f1.toml" in r.stderr


# ----------------------------------------------------------------------------------------------------
# Zenoh TLS settings: every bad file is refused at load time, naming the file, the key and the fix


@pytest.fixture
def tls_fleet(tmp_path, monkeypatch):
    """A fleet dir x/ with certificates in x/certs (leader, f1, f2, monitor); returns (write, certs dir)."""
    from companion.ground.certs import make_fleet_certs

    monkeypatch.chdir(tmp_path)
    d = tmp_path / "x"
    make_fleet_certs(d / "certs", "t", ["leader", "f1", "f2"], monitor=True)
    (d / "fleet.toml").write_text(FLEET + '[all.zenoh]\ntls_ca = "certs/ca.pem"\naccess_control = true\n')

    def write(zenoh_table: str):
        (d / "f1.toml").write_text(F1 + "[zenoh]\n" + zenoh_table)
        return d / "f1.toml"

    return write, d / "certs"


GOOD_TLS = 'listen = ["tls/127.0.0.1:0"]\ntls_cert = "certs/f1.pem"\ntls_key = "certs/f1.key"\n'


def test_a_tls_fleet_with_access_control_loads(tls_fleet):
    write, certs = tls_fleet
    c = load_vehicle_config(write(GOOD_TLS + 'readers = ["monitor", "gcs"]\n'))
    z = c.zenoh
    assert z.tls and z.access_control and z.tls_verify_name
    assert (z.tls_ca, z.tls_cert, z.tls_key) == (certs / "ca.pem", certs / "f1.pem", certs / "f1.key")
    assert z.readers == ("monitor", "gcs")


def _other_ca_cert(tmp: Path) -> Path:
    from companion.ground.certs import make_fleet_certs

    return make_fleet_certs(tmp / "other", "t", ["f1"], monitor=False).members["f1"].cert


def _expired(tmp: Path) -> Path:
    import datetime as dt

    from companion.ground.certs import make_fleet_certs

    old = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=30)
    return make_fleet_certs(tmp / "old", "t", ["f1"], monitor=False, days=1, now=old).members["f1"].cert


@pytest.mark.parametrize("table,key,words", [
    (GOOD_TLS.replace("f1.pem", "f9.pem"), "zenoh.tls_cert", "f9.pem does not exist"),
    (GOOD_TLS.replace('"certs/f1.key"', '"certs"'), "zenoh.tls_key", "is a directory"),
    (GOOD_TLS.replace("f1.key", "ca.pem"), "zenoh.tls_key", "is not a PEM private key"),
    (GOOD_TLS.replace("f1.pem", "f1.key"), "zenoh.tls_cert", "is not a PEM certificate"),
    (GOOD_TLS.replace("f1.pem", "f2.pem").replace("f1.key", "f2.key"), "zenoh.tls_cert", "is for 'f2', not 'f1'"),
    (GOOD_TLS.replace("f1.key", "f2.key"), "zenoh.tls_key", "is not the private key of"),
    ("OTHER_CA", "zenoh.tls_cert", "was not issued by the CA"),
    ("EXPIRED", "zenoh.tls_cert", "is valid only from"),
    (GOOD_TLS.replace("tls/", "tcp/"), "zenoh.listen", "is not encrypted"),
    (GOOD_TLS + 'connect = ["tcp/127.0.0.1:7447"]\n', "zenoh.connect", "is not encrypted"),
    (GOOD_TLS.replace('listen = ["tls/127.0.0.1:0"]\n', ""), "zenoh.listen", "missing"),
    (GOOD_TLS + 'readers = ["f1"]\n', "zenoh.readers", "cannot be a read-only reader"),
], ids=["missing cert", "unreadable key", "key not a key", "cert not a cert", "another member's cert",
        "key of another cert", "cert of another CA", "expired cert", "tcp listen with TLS", "tcp connect with TLS",
        "no listen with TLS", "vehicle as reader"])
def test_bad_tls_settings_name_the_file_key_and_fix(tls_fleet, tmp_path, table, key, words):
    write, certs = tls_fleet
    if table == "OTHER_CA":
        table = GOOD_TLS.replace('"certs/f1.pem"', f'"{_other_ca_cert(tmp_path)}"')
        (certs / "f1.key").write_bytes((tmp_path / "other" / "f1.key").read_bytes())
    elif table == "EXPIRED":
        table = GOOD_TLS.replace('"certs/f1.pem"', f'"{_expired(tmp_path)}"')
        (certs / "f1.key").write_bytes((tmp_path / "old" / "f1.key").read_bytes())
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(write(table))
    msg = str(e.value)
    assert msg.startswith(f"x/f1.toml: {key}: "), msg
    assert words in msg and "fix: " in msg, msg


@pytest.mark.parametrize("zenoh_table,words", [
    ('connect = ["tcp/notanip"]\n', "zenoh.connect"),
    ('listen = ["tcp/127.0.0.1:99999"]\n', "port 99999"),
    ('listen = ["tls/127.0.0.1:7447"]\n', "no certificates"),
])
def test_the_companion_exits_2_with_one_message_and_no_traceback(fleet, zenoh_table, words):
    import subprocess
    import sys

    path = fleet(FLEET, F1 + "[zenoh]\n" + zenoh_table)
    r = subprocess.run([sys.executable, "-m", "companion", "--config", str(path)], capture_output=True, text=True,
                       timeout=60, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and words in r.stderr and "fix: " in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
def test_a_listen_address_not_on_this_host_exits_3_without_a_traceback(fleet):
    """Valid syntax, but the session cannot open: 'could not get ready' (3), one log line, no traceback."""
    import subprocess
    import sys

    path = fleet(FLEET, F1 + '[zenoh]\nlisten = ["tcp/192.0.2.1:7447"]\n')
    r = subprocess.run([sys.executable, "-m", "companion", "--config", str(path), "--log-dir", "logs"],
                       capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr and "cannot open the Zenoh session" in r.stderr and "fix: " in r.stderr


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
