"""Several vehicles in one world: own ports and system ids, shared ground truth."""
import time

import pytest
from pymavlink import mavutil

from simharness import Client, px4_mode, start_sim, stop_and_read_truth, takeoff

pytestmark = [pytest.mark.network, pytest.mark.slow]

WORLD = """
[scenario]
name = "contact_test"

[[vehicle]]
name = "a"
start = [0.0, 0.0, 0.0]
radius_m = 0.4

[[vehicle]]
name = "b"
start = [0.0, 4.0, 0.0]
radius_m = 0.4

[[vehicle]]
name = "c"
start = [10.0, 0.0, 0.0]
radius_m = 0.4

[[vehicle]]
name = "d"
start = [10.0, 4.0, 0.0]
radius_m = 0.4

[[obstacle]]
name = "pillar"
min = [20.0, -1.0, 0.0]
max = [21.0, 1.0, 5.0]
"""


def test_four_vehicles_own_ports_and_sysids_and_a_recorded_contact(procs, tmp_path):
    world = tmp_path / "world.toml"
    world.write_text(WORLD)
    proc, ports, truth = start_sim(procs, 4, world=world, speedup=2.0)
    clients = [Client(port, sysid=i + 1) for i, port in enumerate(ports)]
    try:
        for i, c in enumerate(clients):
            hb = c.heartbeat()
            assert hb.get_srcSystem() == i + 1 and hb.get_srcComponent() == 1
        # fly b into a: both take off, then b is sent to a's position (its local frame starts at b's home)
        a, b = clients[0], clients[1]
        takeoff(a, alt=None)
        takeoff(b, alt=None)
        lp_a = a.recv("LOCAL_POSITION_NED")
        assert -lp_a.z == pytest.approx(2.5, abs=0.3)

        def sp():
            b.m.mav.set_position_target_local_ned_send(0, 2, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                       0.0, -4.0, -2.5, 0, 0, 0, 0, 0, 0, 0, 0)
        for _ in range(20):
            sp()
            time.sleep(0.02)
        assert b.command(176, 1, 6) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        hb = b.wait_until("HEARTBEAT", lambda h: px4_mode(h) == (6, 0), 3.0, keep_streaming=sp)
        assert hb is not None
        lp = b.wait_until("LOCAL_POSITION_NED", lambda m: abs(m.y + 4.0) < 0.8, 15.0, keep_streaming=sp)
        assert lp is not None
        # the untouched vehicles are still on the ground, disarmed, in their own place
        for c in clients[2:]:
            assert c.recv("EXTENDED_SYS_STATE").landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
    finally:
        for c in clients:
            c.close()
    data = stop_and_read_truth(procs, proc, truth)
    contacts = [c for c in data["contacts"] if c["kind"] == "vehicle"]
    assert {(c["a"], c["b"]) for c in contacts} == {("a", "b")}
    assert contacts[0]["min_distance_m"] < 0.8
    assert data["min_separation_by_pair_m"]["c-d"] == pytest.approx(4.0, abs=1e-6)
    assert data["min_obstacle_clearance_m"] > 5.0
    assert [v["api_remote_port"] for v in data["vehicles_detail"]] == ports
    assert [v["sysid"] for v in data["vehicles_detail"]] == [1, 2, 3, 4]
