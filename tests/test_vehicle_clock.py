"""Vehicle time between telemetry messages: rate (sim speedup), lower-envelope offset, reboots."""
import numpy as np
import pytest

from companion.onboard.vehicle_clock import VehicleClock


@pytest.mark.parametrize("rate", [1.0, 2.0, 0.5], ids=lambda r: f"speedup={r}")
def test_fits_rate_and_offset_despite_late_delivery(rate):
    rng = np.random.default_rng(0)
    clk = VehicleClock()
    boot0, local0 = 12.0, 1000.0
    for k in range(600):                    # 50 Hz for 12 s local
        local_sent = local0 + k * 0.02
        delay = 0.001 + rng.exponential(0.004) + (0.05 if k % 37 == 0 else 0.0)
        clk.add(local_sent + delay, boot0 + rate * (local_sent - local0))
    assert clk.rate == pytest.approx(rate, rel=2e-3)
    now = local0 + 12.5
    assert clk.time_boot_s(now) == pytest.approx(boot0 + rate * 12.5, abs=0.01 * max(rate, 1))


def test_unix_time_needs_system_time_and_reboot_resets():
    clk = VehicleClock()
    assert clk.time_boot_s(5.0) is None
    clk.add(5.0, 100.0)
    assert clk.time_boot_s(5.5) == pytest.approx(100.5)   # rate 1 until there is a span to fit
    assert clk.unix_s(5.5) is None
    clk.set_boot_epoch(1_700_000_100.0, 100.0)
    assert clk.unix_s(5.5) == pytest.approx(1_700_000_000.5)
    clk.add(6.0, 0.2)                                      # time_boot went back: the autopilot rebooted
    assert clk.resets == 1 and clk.time_boot_s(6.0) == pytest.approx(0.2)
    clk.add(float("nan"), 1.0)
    assert clk.time_boot_s(6.0) == pytest.approx(0.2)
