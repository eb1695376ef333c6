"""Pure start-up decisions: when a companion must stay passive, and the frame file of a boot."""
import numpy as np

from companion.onboard.frame_origin import FrameOffset
from companion.onboard.mavlink_link import Autopilot, FlightMode, LandedState, Px4MainMode, VehicleTelemetry
from companion.onboard.startup import load_frame, passive_reason, save_frame


def _tel(armed=False, mode=FlightMode.HOLD, landed=LandedState.ON_GROUND):
    return VehicleTelemetry(1.0, 1.0, np.zeros(3), np.zeros(3), 1.0, None, None, armed, mode, Px4MainMode.AUTO, 3, 0,
                            0, 0, landed, 0.1, 0.1, Autopilot.PX4)


def test_a_vehicle_someone_else_flies_is_recognised():
    assert passive_reason(_tel()) is None                                     # PX4 boot: LOITER, disarmed, ground
    assert passive_reason(_tel(landed=LandedState.UNDEFINED)) is None         # no landed state reported yet
    assert "armed" in passive_reason(_tel(armed=True))
    assert "in the air" in passive_reason(_tel(landed=LandedState.IN_AIR))
    assert "RTL" in passive_reason(_tel(mode=FlightMode.RTL, landed=LandedState.UNDEFINED))
    assert "LAND" in passive_reason(_tel(mode=FlightMode.LAND, landed=LandedState.LANDING))
    # landed and disarmed after a failsafe: a new flight may start (the frame check still guards it)
    assert passive_reason(_tel(mode=FlightMode.LAND, landed=LandedState.ON_GROUND)) is None


def test_the_frame_of_a_boot_is_found_again_only_for_that_boot(tmp_path):
    f = FrameOffset((0.5, -0.2, 0.7), (-0.5, 0.2, -0.7), 50)
    p = tmp_path / "v.frame.json"
    save_frame(p, f, 1_800_000_000.0)
    assert load_frame(p, 1_800_000_000.4) == f
    assert load_frame(p, 1_800_000_100.0) is None           # another boot
    assert load_frame(tmp_path / "none.json", 1_800_000_000.0) is None
    p.write_text("{not json")
    assert load_frame(p, 1_800_000_000.0) is None
