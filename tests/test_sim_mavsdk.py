"""A stock MAVSDK 4.x client flies the simulator like a PX4 vehicle: the acceptance test of the sim."""
import asyncio
import math
import time

import pytest

from simharness import start_sim, stop_and_read_truth

pytestmark = [pytest.mark.network, pytest.mark.slow]

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard.offboard import Attitude, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync  # noqa: E402


async def first(gen, cond=lambda _: True, timeout=10.0):
    async def scan():
        async for item in gen:
            if cond(item):
                return item
    try:
        return await asyncio.wait_for(scan(), timeout)
    finally:
        await gen.aclose()


async def mission(port: int) -> dict:
    seen = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        health = await first(tel.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok
                             and h.is_local_position_ok and h.is_home_position_ok, timeout=15.0)
        seen["health_ok"] = health is not None
        await action.arm()
        await first(tel.subscribe_armed(), lambda a: a, 5.0)
        await action.set_takeoff_altitude(3.0)
        await action.takeoff()
        await first(tel.subscribe_in_air(), lambda a: a, 10.0)
        pos = await first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 2.7, 20.0)
        seen["takeoff_alt_m"] = pos.relative_altitude_m
        # offboard attitude: initial setpoint, start, tilt 8 degrees right, hold for > 3 s
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
        await offboard.start()
        t0 = time.monotonic()
        await offboard.set_attitude(Attitude(8.0, 0.0, 0.0, 0.5 / math.cos(math.radians(8.0))))
        att = await first(tel.subscribe_attitude_euler(), lambda a: abs(a.roll_deg - 8.0) < 0.5, 5.0)
        seen["roll_deg"] = att.roll_deg
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
        while time.monotonic() - t0 < 3.5:
            await asyncio.sleep(0.25)
            assert await offboard.is_active()
        seen["offboard_s"] = time.monotonic() - t0
        await offboard.stop()
        await action.land()
        await first(tel.subscribe_in_air(), lambda a: not a, 30.0)
        await first(tel.subscribe_armed(), lambda a: not a, 10.0)
        seen["disarmed"] = True
    return seen


def test_mavsdk_arms_takes_off_flies_offboard_attitude_lands_and_disarms(procs):
    proc, ports, truth = start_sim(procs, 1, speedup=1.0)
    seen = asyncio.run(asyncio.wait_for(mission(ports[0]), 120))
    assert seen["health_ok"]
    assert seen["takeoff_alt_m"] == pytest.approx(3.0, abs=0.35)
    assert abs(seen["roll_deg"] - 8.0) < 0.5
    assert seen["offboard_s"] > 3.0
    assert seen["disarmed"]
    data = stop_and_read_truth(procs, proc, truth)
    v = data["vehicles_detail"][0]
    assert not v["armed"] and v["max_touchdown_speed_mps"] < 1.0
    assert v["stats"].get("rx_setpoints", 0) > 50
