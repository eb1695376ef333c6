"""MAVLink 2 signing between the companion's link and a real ``python -m sim`` process over UDP: in control
with a signed link, unsigned or wrongly signed commands and heartbeats from others change nothing; a key is
provisioned with SETUP_SIGNING."""
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from companion.onboard.mavlink_link import (CommandTimeout, FlightMode, MavlinkLink, SetpointStreamer,
                                            SigningSettings)
from companion.onboard.setpoint import SetpointController
from conftest import free_udp_ports
from mavsign import enable_signing, read_key, write_key
from simharness import start_sim, stop_and_read_truth
from test_mavlink_link import fly_to_hover, hover_callback

LOITER = (1, 4, 3)   # DO_SET_MODE params: custom, AUTO, LOITER


@pytest.fixture
def keydir(tmp_path):
    d = tmp_path / "keys"
    d.mkdir(mode=0o700)
    write_key(d / "1.key")
    return d


class _Gcs:
    """A MAVLink 2 sender on its own socket (pymavlink's mavutil would speak MAVLink 1 by default)."""

    def __init__(self, port, key=None, sysid=250, compid=190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.dest = ("127.0.0.1", port)
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            enable_signing(self.mav, key, 0, time.time())

    def write(self, buf):
        self.sock.sendto(buf, self.dest)

    def close(self):
        self.sock.close()


def _gcs(sim_port, key=None):
    return _Gcs(sim_port, key)


@pytest.mark.network
@pytest.mark.slow
def test_signed_link_keeps_control_against_unsigned_and_forged_commands_and_heartbeats(procs, keydir):
    key = read_key(keydir / "1.key")
    sim_port = free_udp_ports(1)[0]
    proc, ports, truth = start_sim(procs, 1, "--local-port-base", str(sim_port), "--signing-key-dir", str(keydir))
    link = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, link_loss_s=3.0,
                       signing=SigningSettings(key))
    streamer = None
    gcs = [_gcs(sim_port), _gcs(sim_port, key=bytes(32 * [5]))]
    spoof = _Gcs(ports[0], sysid=1, compid=1)
    try:
        link.connect(10.0)
        assert link.pinned_endpoint == ("127.0.0.1", sim_port)
        tel = fly_to_hover(link, alt_m=3.0)
        ctrl = SetpointController(hover_thrust_frac=0.5)
        streamer = SetpointStreamer(link, 50.0, hover_callback(link, ctrl, tel.pos_ned_m.copy(), 0.0)).start()
        time.sleep(1.2)
        link.start_offboard()
        for _ in range(5):
            for g in gcs:    # unsigned, then signed with the wrong key: a GCS or attacker asks for LOITER / disarm
                g.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, *LOITER, 0, 0, 0, 0)
                g.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
            # and a heartbeat claiming the vehicle is in LOITER, sent to the companion
            spoof.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                     mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED,
                                     (3 << 24) | (4 << 16), mav.MAV_STATE_ACTIVE)
            time.sleep(0.3)
        tel = link.telemetry()
        assert link.in_control and not link.offboard_lost_to_other and streamer.running
        assert tel.mode is FlightMode.OFFBOARD and tel.armed
        assert link.stats["rx_foreign_endpoint"] >= 5
        assert link.stats.get("rx_sig_bad_signature", 0) == 0 and link.stats["rx_messages"] > 100
    finally:
        if streamer is not None:
            streamer.stop()
        for g in gcs:
            g.close()
        spoof.close()
        link.close()
    data = stop_and_read_truth(procs, proc, truth)
    st = data["vehicles_detail"][0]["stats"]
    assert st.get("dropped_sig_unsigned", 0) >= 10 and st.get("dropped_sig_bad_signature", 0) >= 10
    assert data["vehicles_detail"][0]["final_mode"] == "OFFBOARD"


@pytest.mark.network
def test_setup_signing_provisions_the_key_and_unsigned_commands_are_then_ignored(procs, tmp_path):
    key = write_key(tmp_path / "v.key")
    sim_port = free_udp_ports(1)[0]
    proc, ports, truth = start_sim(procs, 1, "--local-port-base", str(sim_port), "--accept-setup-signing")
    plain = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, link_loss_s=3.0)
    try:
        plain.connect(10.0)
        plain.send_setup_signing(key)
        time.sleep(0.3)
        with pytest.raises(CommandTimeout):   # the vehicle now drops what this unsigned link sends
            plain.command_long(mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,), 1.0, retries=1)
    finally:
        plain.close()
    signed = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, link_loss_s=3.0,
                         signing=SigningSettings(key))
    try:
        signed.connect(5.0)
        assert signed.read_params(["COM_OF_LOSS_T"])["COM_OF_LOSS_T"] == pytest.approx(1.0)
        assert signed.stats.get("rx_sig_unsigned", 0) == 0
    finally:
        signed.close()
    data = stop_and_read_truth(procs, proc, truth)
    st = data["vehicles_detail"][0]["stats"]
    assert st.get("setup_signing") == 1 and st.get("dropped_sig_unsigned", 0) >= 1


def test_sim_refuses_a_missing_key_with_exit_2(procs, tmp_path):
    proc, _, _ = start_sim(procs, 1, "--signing-key-dir", str(tmp_path / "nokeys"))
    assert proc.wait(30) == 2
    out = proc.log_path.read_text()
    assert "1.key" in out and "python -m mavsign create" in out and "Traceback" not in out


@pytest.mark.network
def test_mavsign_provision_gives_the_sim_its_key(procs, tmp_path):
    import os
    import subprocess
    import sys
    key = write_key(tmp_path / "1.key")
    sim_port = free_udp_ports(1)[0]
    proc, ports, truth = start_sim(procs, 1, "--local-port-base", str(sim_port), "--accept-setup-signing")
    r = subprocess.run([sys.executable, "-m", "mavsign", "provision", "--url", f"udpin:127.0.0.1:{ports[0]}",
                        "--sysid", "1", str(tmp_path / "1.key")], capture_output=True, text=True, timeout=60,
                       env=dict(os.environ))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "signs with the key" in r.stdout
    signed = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, signing=SigningSettings(key))
    try:
        signed.connect(5.0)
    finally:
        signed.close()
    stop_and_read_truth(procs, proc, truth)
