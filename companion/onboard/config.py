"""Per-vehicle deployment configuration: layered TOML files -> one frozen ``VehicleConfig``.

Layering (like Crazyswarm2's all / robot_types / robots): a **fleet file** holds defaults for every
vehicle and per-type overrides, a **vehicle file** names its fleet file and type and overrides anything.
Precedence: vehicle file > ``[types.<type>]`` > ``[all]`` > built-in defaults. Tables merge key by key.

Fleet file (``config/fleets/<fleet>/fleet.toml``)::

    [fleet]
    name = "sitl_demo"            # Zenoh key prefix: formation/<name>/<vehicle>/...
    description = "..."           # optional
    [all]                         # any vehicle-file key below except name/fleet_file/type
    scenario = "../../scenarios/leader_avoidance.toml"
    [all.zenoh]
    lease_ms = 1000
    [types.sitl_quad]             # the same keys again, for vehicles with type = "sitl_quad"
    [types.sitl_quad.limits]
    tilt_max_deg = 25.0

Vehicle file (``config/fleets/<fleet>/f1.toml``)::

    fleet_file = "fleet.toml"     # relative to this file
    type = "sitl_quad"            # optional; must be a [types.*] table of the fleet file
    name = "f1"                   # must be a vehicle of the scenario, with the same role
    role = "follower"
    slot = [2.0, -2.0, 0.0]       # optional: default from the scenario
    home = [-2.0, -2.0, 0.0]      # world position of the vehicle's surveyed start (the frame is latched there)
    [mavlink]
    url = "udpin:127.0.0.1:14541"

The tables and their keys are the fields of the dataclasses below (``[mavlink]`` -> ``MavlinkConfig``,
``[limits]`` -> ``LimitsConfig`` with ``[limits.geofence]``, ``[mpc]`` with ``[mpc.leader]`` /
``[mpc.follower]`` / their ``.limits`` sub-tables, ``[stream]``, ``[zenoh]``, ``[timeouts]``,
``[failsafe]``, ``[lost]`` -> overrides of ``companion.core.lost.LostLimits``, ``[logging]``, ``[startup]``
-> ``StartupConfig``, ``[geodetic]`` -> ``origin = [lat_deg, lon_deg, alt_amsl_m]`` of the world frame
and ``start_tol_xy_m`` / ``start_tol_z_m``, checked against the vehicle's GPS before take-off,
``frame_origin.GeoStartSettings``). Angles are given in degrees in the files (``*_deg``, ``*_degps``) and
exposed in radians. Relative paths (``scenario``, ``logging.run_dir``, ``fleet_file``) are relative to
the file that sets them.

Every problem raises ``ConfigError`` naming the file where the bad value is (fleet or vehicle file), the
dotted key as written in that file, and the fix::

    config/fleets/x/f1.toml: stream.rate_hz: 20 is below the minimum 50 Hz; fix: set stream.rate_hz >= 50

Unknown keys are errors, so typos never pass.
"""
from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Iterable, Mapping

from companion.core.elements import TransitionLimits
from companion.core.frames import cfg_to_ned, ned_to_cfg
from companion.scenario import Role, Scenario, ScenarioError, Slot

log = logging.getLogger(__name__)

FLEET_DIR = Path(__file__).resolve().parents[2] / "config" / "fleets"
MIN_SETPOINT_RATE_HZ = 50.0  # PX4/ArduPilot offboard attitude control wants a steady >= 50 Hz stream
_NAME_RE = re.compile(r"[A-Za-z0-9_\-]{1,32}")


class ConfigError(ValueError):
    """A deployment config file is missing, unreadable or invalid; the message names file, key, fix."""


class Autopilot(enum.Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class ZenohMode(enum.Enum):
    PEER = "peer"
    CLIENT = "client"


class LeaderLostAction(enum.Enum):
    """What a follower does when the leader's state/plan is stale or its liveliness is gone."""

    HOLD = "hold"  # hover in place; land after ``FailsafeConfig.leader_lost_land_after_s``
    LAND = "land"  # land at once
    SUCCEED = "succeed"  # the first follower of ``FailsafeConfig.succession`` alive leads on the leader's last plan


class LinkLossAction(enum.Enum):
    """Companion <-> autopilot link lost: the companion must stop commanding (it cannot do anything else).

    The vehicle is then in the hands of the autopilot's own failsafe, which must be configured: PX4
    ``COM_OF_LOSS_T`` (offboard loss timeout, s) and ``COM_OBL_RC_ACT`` (action: hold/land/RTL);
    ArduPilot ``FS_GCS_ENABLE`` / guided timeout. ``FailsafeConfig.autopilot_expectation`` documents
    the expected behaviour for the operator.
    """

    STOP_COMMANDING = "stop_commanding"


class MpcFailureAction(enum.Enum):
    """Solves failing or too slow: fly the last plan's tail, then hover, then land (README, failsafes)."""

    TAIL_THEN_HOVER_THEN_LAND = "tail_then_hover_then_land"


class PeerLostAction(enum.Enum):
    """A peer's state is stale or its liveliness is gone: it stays in the world as a stopped obstacle at
    its last known position (thesis 7.3 failure tolerance)."""

    STOPPED_OBSTACLE = "stopped_obstacle"


# ----------------------------------------------------------------------------------------------------
# the config tree


@dataclass(frozen=True)
class MavlinkConfig:
    """How the companion talks to its autopilot.

    Attributes
    ----------
    url : str
        pymavlink connection string: ``udpin:127.0.0.1:14540`` (SITL), ``udpout:192.168.1.5:14550``,
        ``/dev/ttyAMA0`` (serial; see ``baud``).
    baud : int
        Serial baud rate (ignored for UDP/TCP), default 921600.
    source_system : int
        Our MAVLink system id, 1-255 (companions share the autopilot's id), default 1.
    source_component : int
        Our component id, 1-255, default 191 (MAV_COMP_ID_ONBOARD_COMPUTER).
    autopilot : Autopilot
        ``"px4"`` | ``"ardupilot"``: thrust semantics and mode numbers depend on it.
    target_system : int or None
        The autopilot's system id; None (default): the first autopilot heard.
    target_component : int
        Default 1 (MAV_COMP_ID_AUTOPILOT1).
    autopilot_endpoint : (str, int) or None
        ``"HOST:PORT"`` the autopilot sends from (UDP); frames from any other address are dropped.
        None (default): the first sender that passes the checks is pinned.
    signing_key_file : Path or None
        The vehicle's 32-byte MAVLink 2 signing key (``python -m mavsign create FILE``; owner-only
        permissions). None (default): unsigned link.
    require_signing : bool
        With a key: drop every unsigned frame (default true; false only while provisioning).
    signing_max_skew_s : float
        Allowed distance of a signed frame's timestamp from our clock, s (default 60).
    signing_reorder_window_s : float
        A signed frame not seen before is accepted up to this far behind the newest timestamp of its
        stream (a frame the network reordered), s (default 0.5; 0: strictly increasing timestamps).
    """

    url: str
    baud: int = 921600
    source_system: int = 1
    source_component: int = 191
    autopilot: Autopilot = Autopilot.PX4
    target_system: int | None = None
    target_component: int = 1
    autopilot_endpoint: tuple[str, int] | None = None
    signing_key_file: Path | None = None
    require_signing: bool = True
    signing_max_skew_s: float = 60.0
    signing_reorder_window_s: float = 0.5


@dataclass(frozen=True)
class Geofence:
    """World box the vehicle must stay in, NED metres (given as config-frame corners ``min``/``max``)."""

    min_ned_m: tuple[float, float, float]
    max_ned_m: tuple[float, float, float]

    def contains(self, pos_ned_m) -> bool:
        return all(lo <= float(p) <= hi for lo, p, hi in zip(self.min_ned_m, pos_ned_m, self.max_ned_m))


@dataclass(frozen=True)
class LimitsConfig:
    """Hard limits the setpoint layer enforces whatever the planner says.

    Attributes
    ----------
    v_xy_max_mps : float
        Horizontal speed, m/s (default 3).
    v_up_max_mps, v_down_max_mps : float
        Climb / descent rate, m/s, both > 0 (defaults 1.5 / 1.0).
    tilt_max_rad : float
        Tilt of the attitude setpoint, rad (file: ``tilt_max_deg``, 0 < . < 60, default 30).
    yaw_rate_max_radps : float
        Yaw rate, rad/s (file: ``yaw_rate_max_degps``, default 90).
    geofence : Geofence or None
        Optional ``[limits.geofence]`` with ``min``/``max = [x_north_m, y_east_m, alt_up_m]`` (world).
    """

    v_xy_max_mps: float = 3.0
    v_up_max_mps: float = 1.5
    v_down_max_mps: float = 1.0
    tilt_max_rad: float = math.radians(30.0)
    yaw_rate_max_radps: float = math.radians(90.0)
    geofence: Geofence | None = None


@dataclass(frozen=True)
class MpcConfig:
    """Planner overrides on top of the scenario's ``[planner]`` table.

    Attributes
    ----------
    replan_period_s : float or None
        Re-plan / MPC period, s; None: the scenario's ``leader_period_s`` / ``follower_period_s``.
    leader, follower : Mapping
        Field overrides of ``companion.core.leader.LeaderSettings`` / ``companion.core.follower.FollowerSettings``
        (names checked; a ``limits`` sub-table becomes ``TransitionLimits``). They win over the scenario's.
    """

    replan_period_s: float | None = None
    leader: Mapping[str, Any] = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    follower: Mapping[str, Any] = dataclasses.field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class StreamConfig:
    """The setpoint stream and its feedback on the measured state.

    Attributes
    ----------
    rate_hz : float
        SET_ATTITUDE_TARGET rate, Hz, 50-500 (default 50).
    kp_xy_1ps2, kp_z_1ps2 : float
        Position error -> acceleration gains, 1/s^2 (horizontal, vertical), >= 0.
    kv_xy_1ps, kv_z_1ps : float
        Velocity error -> acceleration gains, 1/s, >= 0.
    """

    rate_hz: float = 60.0
    kp_xy_1ps2: float = 1.0
    kp_z_1ps2: float = 2.0
    kv_xy_1ps: float = 2.0
    kv_z_1ps: float = 3.0


@dataclass(frozen=True)
class ZenohConfig:
    """The Zenoh session of the bus (see docs/ZENOH.md for why these defaults and for the security keys).

    Attributes
    ----------
    mode : ZenohMode
        ``"peer"`` (default) or ``"client"`` (then ``connect`` must name a router).
    listen, connect : tuple of str
        Endpoints like ``tcp/127.0.0.1:7447`` or ``tcp/0.0.0.0:0``. Peers must be able to link
        directly: with gossip on, each peer listens and connects to one rendezvous and the mesh forms.
    lease_ms : int
        ``transport/link/tx/lease``, ms (100-60000, default 1000): a frozen vehicle is seen dead after
        about 0.75 of this.
    multicast : bool
        Multicast scouting (default false: it floods every interface).
    gossip : bool
        Gossip scouting (default true: it completes the peer mesh).
    shm : bool
        Shared-memory transport (default false: it leaves files in /dev/shm).
    tls_ca, tls_cert, tls_key : Path or None
        Mutual TLS (all three or none): the fleet CA certificate, this vehicle's certificate (common
        name = the vehicle name) and its private key, PEM files from ``python -m companion.ground.certs``.
        With them every endpoint must be ``tls/`` (or ``quic/``) and only holders of a certificate of
        the fleet CA can link.
    tls_verify_name : bool
        Check that the certificate of the node we connect to names the address we dialled (its subject
        alternative names; default true).
    access_control : bool
        Zenoh access control (needs TLS): each member may publish only on its own keys and liveliness
        token, ``readers`` only subscribe; everything else is denied (default false).
    readers : tuple of str
        Certificate common names allowed to read the fleet and publish nothing (default ``("monitor",)``).
    max_future_s : float
        A received message stamped more than this ahead of our vehicle time is dropped as out of range
        (default 2 s, 0.05-60).
    """

    mode: ZenohMode = ZenohMode.PEER
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = 1000
    multicast: bool = False
    gossip: bool = True
    shm: bool = False
    tls_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_verify_name: bool = True
    access_control: bool = False
    readers: tuple[str, ...] = ("monitor",)
    max_future_s: float = 2.0

    @property
    def tls(self) -> bool:
        """Mutual TLS is configured."""
        return self.tls_ca is not None


@dataclass(frozen=True)
class TimeoutsConfig:
    """Ages after which data counts as lost, s (local monotonic receive time unless stated).

    Attributes
    ----------
    link_loss_s : float
        No autopilot heartbeat for this long -> link lost (3-5 s, docs/MAVLINK.md B.2; default 3). Counted
        on the autopilot's clock: while it runs slower than real time (a loaded simulator: its 1 Hz
        heartbeat then comes less often in local time) the local wait is ``link_loss_s / rate``, at most
        ``link_loss_max_s``.
    link_loss_max_s : float
        Longest local wait for the heartbeat however slow the autopilot's clock runs, s (default 6;
        ``link_loss_s``-10).
    peer_stale_s : float
        A peer's state older than this is not used (default 1.0, as CTU MRS).
    leader_lost_s : float
        Leader state/plan missing this long (or liveliness gone) -> ``on_leader_lost`` (default 1.5,
        >= peer_stale_s).
    plan_stale_s : float
        A peer's plan older than this is not used (default 2.0).
    offboard_confirm_s : float
        Wait this long for the autopilot's HEARTBEAT to show offboard after the command (default 2.0).
    max_solve_s : float
        A solve taking longer than this counts as a failure (default 0.4; <= the re-plan period). A
        leader's late solve is not adopted; it flies its current plan on while that plan's tail passes
        the planner's check again (``companion.core.formation.late_leader_result``).
    plan_heartbeat_s : float
        In formation flight a vehicle that has published no plan for this long (a solve still running)
        publishes the plan it is flying again, so that the others never take a long solve for a lost
        vehicle (default 0.5; below ``leader_lost_s`` and ``plan_stale_s``).
    """

    link_loss_s: float = 3.0
    link_loss_max_s: float = 6.0
    peer_stale_s: float = 1.0
    leader_lost_s: float = 1.5
    plan_stale_s: float = 2.0
    offboard_confirm_s: float = 2.0
    max_solve_s: float = 0.4
    plan_heartbeat_s: float = 0.5


@dataclass(frozen=True)
class FailsafeConfig:
    """Failure reactions (the README's failsafe table).

    Attributes
    ----------
    on_leader_lost : LeaderLostAction
        ``"hold"`` (default), ``"land"`` or ``"succeed"`` (leader loss with succession: the first follower
        of ``succession`` still alive takes over the leader's last published plan and leads the formation
        to the goal, the others re-slot on it; nobody left: hold).
    leader_lost_land_after_s : float
        With ``hold``: land after holding this long without the leader, s (default 10).
    on_link_loss : LinkLossAction
        Always ``"stop_commanding"``.
    autopilot_expectation : str
        What the autopilot's own failsafe is expected to do then (documentation for the operator).
    on_mpc_failure : MpcFailureAction
        ``"tail_then_hover_then_land"``.
    mpc_tail_max_s : float
        Fly the last good plan's tail at most this long, s (default 2.0).
    mpc_hover_s : float
        Then hover this long before landing, s (default 5.0).
    mpc_escape_max_s : float
        Inside a lost peer's region or a downwash column the checked way out is flown instead of the
        hover and, for at most this much longer, instead of the landing, s (default 15.0).
    on_peer_lost : PeerLostAction
        ``"stopped_obstacle"``.
    geofence_land_after_s : float
        Outside the geofence: hold (the autopilot's HOLD) this long, then land, s (default 5).
    succession : tuple of str
        With ``on_leader_lost = "succeed"``: follower names in the order they take over (default: the
        scenario's followers in file order). Every name must be a follower of the scenario.
    offboard_loss_actions : tuple of OffboardLossAction
        What the autopilot may do when the companion's setpoints or heartbeats stop (the pre-flight
        audit reads its parameters and refuses to take control otherwise): default ``["land", "hold"]``;
        ``"return"`` is accepted only when the autopilot's return altitude clears every obstacle of the
        scenario and the formation's altitude band by ``return_clearance_m``.
    set_autopilot_params : bool
        Default false: the audit only checks. True: the companion sets the failsafe parameters to the
        first allowed action (and the thrust option on ArduPilot) before arming, and logs what it set.
    setpoint_loss_max_s : float
        Longest the autopilot may keep flying the last setpoint before its failsafe (PX4 COM_OF_LOSS_T,
        ArduPilot GUID_TIMEOUT), s (default 3.0; PX4's default is 1.0).
    gcs_loss_max_s : float
        Longest ArduPilot may wait for the companion's heartbeat before its GCS failsafe
        (FS_GCS_TIMEOUT), s (default 5.0).
    return_clearance_m : float
        Margin a return altitude must keep above every obstacle top and the formation's highest
        altitude, m (default 1.0).
    """

    on_leader_lost: LeaderLostAction = LeaderLostAction.HOLD
    leader_lost_land_after_s: float = 10.0
    on_link_loss: LinkLossAction = LinkLossAction.STOP_COMMANDING
    autopilot_expectation: str = ("PX4: offboard loss after COM_OF_LOSS_T, then the COM_OBL_RC_ACT action; "
                                  "ArduPilot: GUID_TIMEOUT, then the FS_GCS_ENABLE action (both audited)")
    on_mpc_failure: MpcFailureAction = MpcFailureAction.TAIL_THEN_HOVER_THEN_LAND
    mpc_tail_max_s: float = 2.0
    mpc_hover_s: float = 5.0
    mpc_escape_max_s: float = 15.0
    on_peer_lost: PeerLostAction = PeerLostAction.STOPPED_OBSTACLE
    geofence_land_after_s: float = 5.0
    succession: tuple[str, ...] = ()
    offboard_loss_actions: tuple["OffboardLossAction", ...] = ()
    set_autopilot_params: bool = False
    setpoint_loss_max_s: float = 3.0
    gcs_loss_max_s: float = 5.0
    return_clearance_m: float = 1.0

    def __post_init__(self):
        if not self.offboard_loss_actions:
            object.__setattr__(self, "offboard_loss_actions", (OffboardLossAction.LAND, OffboardLossAction.HOLD))


class OffboardLossAction(enum.Enum):
    """What an autopilot does on its own when the companion goes silent (its failsafe)."""

    LAND = "land"        # land where it is
    HOLD = "hold"        # hold position (PX4 Hold, ArduPilot Brake)
    RETURN = "return"    # climb to the return altitude and fly home
    NONE = "none"        # keeps flying or only levels: never acceptable
    OTHER = "other"      # disarm, terminate, mission, ...: never acceptable


# Per-autopilot start-up times (s): how long to wait for the first heartbeat, for readiness (position
# estimate + pre-arm checks), and for arming to be accepted. ArduPilot on GPS needs ~42 s from boot before
# it has a local position at all; PX4 ~5 s, but its estimate may wander for tens of seconds on a busy
# machine before the frame can be latched (the latch retries for the ready time).
AUTOPILOT_STARTUP_DEFAULTS_S = {
    "px4": {"connect_timeout_s": 30.0, "autopilot_ready_timeout_s": 60.0, "arm_timeout_s": 15.0},
    "ardupilot": {"connect_timeout_s": 30.0, "autopilot_ready_timeout_s": 90.0, "arm_timeout_s": 60.0},
}


@dataclass(frozen=True)
class StartupBudgets:
    """Every start-up wait of one vehicle, s (from ``StartupConfig.budgets``).

    ``leader_wait_s`` (the leader waits this long for every follower hovering at its start, then starts
    anyway) exceeds a follower's own start-up budget ``vehicle_startup_s`` (origin latch, arming,
    take-off, offboard); ``follower_wait_s`` (a hovering follower waits this long for the leader's
    first plan, then lands) exceeds the leader's start-up budget plus ``leader_wait_s`` and the start
    delay. So one slow vehicle never makes another give up first.
    """

    connect_timeout_s: float
    autopilot_ready_timeout_s: float
    arm_timeout_s: float
    takeoff_timeout_s: float
    vehicle_startup_s: float
    leader_wait_s: float
    follower_wait_s: float


@dataclass(frozen=True)
class StartupConfig:
    """The start-up sequence: waits, the frame latch and the take-off checks (``[startup]``).

    Attributes
    ----------
    connect_timeout_s, autopilot_ready_timeout_s, arm_timeout_s : float or None
        Waits for the first heartbeat, for readiness (local position and pre-arm checks) and for arming,
        s; None (default): the autopilot's (``AUTOPILOT_STARTUP_DEFAULTS_S``: ArduPilot 30 / 90 / 60,
        PX4 30 / 60 / 15).
    takeoff_timeout_s : float
        From the take-off command to the hover at the start altitude, s (default 40).
    leader_wait_s : float or None
        The leader's wait for every follower hovering at its start, s; None (default): derived, a
        follower's start-up budget + 15 s. A value below a follower's budget is refused.
    origin_window_s : float
        Averaging window of the frame latch on the ground, s (default 1.0).
    start_tol_xy_m, start_tol_z_m : float
        How far from its expected local position a vehicle may stand and still count as on its start,
        m (defaults 1.0 / 3.0: on a loaded machine PX4 SIH's estimate stood up to 2.5 m below its origin on
        the ground; the vertical offset is latched, the horizontal one says where the vehicle is).
    rest_speed_mps : float
        "At rest" (frame latch, stop fault, take-off hover): speed at or below this, m/s (default 0.4:
        a real autopilot's hold wanders at 0.1-0.3 m/s under GPS noise).
    alt_tol_m : float
        Take-off altitude check tolerance on the estimated altitude, m (default 1.0: estimators err by up
        to ~1 m vertically).
    """

    connect_timeout_s: float | None = None
    autopilot_ready_timeout_s: float | None = None
    arm_timeout_s: float | None = None
    takeoff_timeout_s: float = 40.0
    leader_wait_s: float | None = None
    origin_window_s: float = 1.0
    start_tol_xy_m: float = 1.0
    start_tol_z_m: float = 3.0
    rest_speed_mps: float = 0.4
    alt_tol_m: float = 1.0

    def follower_budget_s(self, autopilot: "Autopilot", offboard_s: float = 10.0) -> float:
        d = AUTOPILOT_STARTUP_DEFAULTS_S[autopilot.value]
        arm = self.arm_timeout_s if self.arm_timeout_s is not None else d["arm_timeout_s"]
        return self.origin_window_s + 5.0 + arm + self.takeoff_timeout_s + offboard_s

    def budgets(self, autopilot: "Autopilot", start_delay_s: float = 1.5) -> StartupBudgets:
        """All waits, derived from each other (see ``StartupBudgets``)."""
        d = AUTOPILOT_STARTUP_DEFAULTS_S[autopilot.value]
        pick = lambda k: getattr(self, k) if getattr(self, k) is not None else d[k]  # noqa: E731
        budget = self.follower_budget_s(autopilot)
        lw = self.leader_wait_s if self.leader_wait_s is not None else budget + 15.0
        return StartupBudgets(pick("connect_timeout_s"), pick("autopilot_ready_timeout_s"), pick("arm_timeout_s"),
                              self.takeoff_timeout_s, budget, lw, budget + lw + start_delay_s + 15.0)


@dataclass(frozen=True)
class LoggingConfig:
    """Attributes
    ----------
    run_dir : Path
        Directory for this vehicle's logs (default ``runs/<fleet>/<name>`` under the working directory).
    level : str
        ``"DEBUG"`` | ``"INFO"`` (default) | ``"WARNING"`` | ``"ERROR"``.
    """

    run_dir: Path
    level: str = "INFO"


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle's validated deployment config.

    Attributes
    ----------
    fleet : str
        Zenoh key prefix (``formation/<fleet>/...``), from the fleet file's ``[fleet].name``.
    name : str
        The vehicle's name (a scenario vehicle; also its Zenoh key chunk).
    role : Role
    type : str or None
        The ``[types.*]`` entry used.
    slot : Slot or None
        Followers: ``(p, q, r)`` m: p behind the leader along its path, q > 0 to its right, r > 0 above.
    mavlink : MavlinkConfig
    home_cfg : tuple of 3 floats
        World position of the vehicle's surveyed start, ``[x_north_m, y_east_m, alt_up_m]``. The offset of
        the autopilot's local frame is latched there on the ground (``frame_origin``), never assumed.
    scenario_path : Path
        The fleet's scenario (obstacles, goal, formation, planner settings).
    limits, mpc, stream, zenoh, timeouts, failsafe, logging, startup
        See the classes.
    lost : mapping
        ``[lost]``: overrides of ``companion.core.lost.LostLimits`` (how a peer that went silent is modelled:
        its braking deceleration, how long its autopilot keeps flying its last setpoint beyond the published
        timeout, how far it may stray from its plan...); its speed limits are always ``[limits]``.
    files : tuple of Path
        The files this config was read from (vehicle file first).
    simulated : bool
        The fleet file's ``[fleet] simulated = true``: a fleet flying a simulator on this computer (written
        by ``fleet_configs_for_scenario``; its MAVLink links must be UDP to loopback or 198.18.0.0/15). Only a
        simulated fleet may be started with ``--inject-faults`` (``companion/onboard/fault_gate.py``).
    """

    fleet: str
    name: str
    role: Role
    type: str | None
    slot: Slot | None
    mavlink: MavlinkConfig
    home_cfg: tuple[float, float, float]
    scenario_path: Path
    limits: LimitsConfig
    mpc: MpcConfig
    stream: StreamConfig
    zenoh: ZenohConfig
    timeouts: TimeoutsConfig
    failsafe: FailsafeConfig
    logging: LoggingConfig
    files: tuple[Path, ...] = ()
    simulated: bool = False
    startup: StartupConfig = StartupConfig()
    geodetic: object = None     # frame_origin.GeoStartSettings, or None: no [geodetic] (local check only)
    lost: Mapping[str, Any] = dataclasses.field(default_factory=lambda: MappingProxyType({}))   # [lost]: companion.core.lost.LostLimits overrides

    @property
    def home_ned_m(self) -> tuple[float, float, float]:
        """World NED position of the surveyed start, m (where the frame offset is latched)."""
        return tuple((cfg_to_ned(self.home_cfg) + 0.0).tolist())  # + 0.0: no -0.0 altitudes

    @property
    def key_prefix(self) -> str:
        return f"formation/{self.fleet}"

    def load_scenario(self) -> Scenario:
        from companion import scenario

        return scenario.load(self.scenario_path)

    def replan_period_s(self, sc: Scenario) -> float:
        if self.mpc.replan_period_s is not None:
            return self.mpc.replan_period_s
        return sc.leader_period_s if self.role is Role.LEADER else sc.follower_period_s

    def leader_settings(self, sc: Scenario):
        """``LeaderSettings``: defaults < ``sc.leader_defaults()`` (from the formation) < scenario
        ``[planner.leader]`` < ``[mpc.leader]``."""
        from companion.core.leader import LeaderSettings

        return _settings(LeaderSettings, {**sc.leader_defaults(), **sc.leader_overrides, **self.mpc.leader},
                         self.files[0], "mpc.leader")

    def follower_settings(self, sc: Scenario):
        """``FollowerSettings``: defaults < ``sc.follower_defaults()`` (speed margin over the leader's cruise,
        within ``[limits] v_xy_max_mps``) < scenario ``[planner.follower]`` < ``[mpc.follower]``."""
        from companion.core.follower import FollowerSettings

        derived = sc.follower_defaults(v_xy_max_mps=self.limits.v_xy_max_mps)
        return _settings(FollowerSettings, {**derived, **sc.follower_overrides, **self.mpc.follower},
                         self.files[0], "mpc.follower")


# ----------------------------------------------------------------------------------------------------
# schema: which keys exist (sections are tables; everything else is a leaf value)

_SECTIONS = {"mavlink", "limits", "limits.geofence", "mpc", "stream", "zenoh", "timeouts", "failsafe",
             "logging", "startup", "geodetic"}
_OPEN_SECTIONS = ("mpc.leader", "mpc.follower", "lost")  # keys checked against the settings dataclasses
#: ``LostLimits`` fields ``[lost]`` may not set: they come from ``[limits]`` and the scenario's ground
_LOST_FIXED = {"v_xy_max_mps": "[limits] v_xy_max_mps", "v_up_max_mps": "[limits] v_up_max_mps",
               "v_down_max_mps": "[limits] v_down_max_mps", "ground_z_ned_m": "the scenario's [world] ground"}
_TOP_LEAVES = {"name", "role", "slot", "home", "scenario"}
_LEAVES = _TOP_LEAVES | {
    *(f"mavlink.{k}" for k in ("url", "baud", "source_system", "source_component", "autopilot",
                                "target_system", "target_component", "autopilot_endpoint",
                                "signing_key_file", "require_signing", "signing_max_skew_s",
                                "signing_reorder_window_s")),
    *(f"limits.{k}" for k in ("v_xy_max_mps", "v_up_max_mps", "v_down_max_mps", "tilt_max_deg",
                               "yaw_rate_max_degps")),
    "limits.geofence.min", "limits.geofence.max", "mpc.replan_period_s",
    *(f"stream.{f.name}" for f in dataclasses.fields(StreamConfig)),
    *(f"zenoh.{f.name}" for f in dataclasses.fields(ZenohConfig)),
    *(f"timeouts.{f.name}" for f in dataclasses.fields(TimeoutsConfig)),
    *(f"failsafe.{f.name}" for f in dataclasses.fields(FailsafeConfig)),
    "logging.run_dir", "logging.level",
    *(f"startup.{f.name}" for f in dataclasses.fields(StartupConfig)),
    "geodetic.origin", "geodetic.start_tol_xy_m", "geodetic.start_tol_z_m",
}

#: a fleet origin farther than this from a vehicle's start is refused: the flat-earth conversion
#: (``companion.core.frames.GeodeticFrame``) is documented for a few hundred metres
GEODETIC_MAX_RANGE_M = 1000.0


@dataclass(frozen=True)
class _Val:
    value: Any
    file: str   # file name as shown in messages
    key: str    # dotted key as written in that file
    base: Path  # directory relative paths in this value are taken from


_MISSING = object()


def _show(path: Path) -> str:
    """A path as the user would type it: relative to the working directory when below it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _fail(file: str, key: str, problem: str, fix: str):
    raise ConfigError(f"{file}: {key}: {problem}; fix: {fix}")


def _read_toml(path: Path, shown: str, what: str, referrer: tuple[str, str] | None = None) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        if referrer is not None:
            _fail(referrer[0], referrer[1], f"{what} {shown} does not exist",
                  f"give the path of an existing {what}, relative to {referrer[0]}")
        raise ConfigError(f"{shown}: no such {what}; fix: give the path of an existing file") from None
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot read ({exc}); fix: check the path and permissions") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: not valid TOML ({exc}); fix: correct the syntax") from None


def _flatten(t: Mapping, prefix: str, shown_prefix: str, file: str, base: Path, out: dict[str, _Val]):
    """Flatten a layer into dotted keys; unknown keys and tables-for-values are errors here."""
    for k, v in t.items():
        key = f"{prefix}{k}"
        shown = f"{shown_prefix}{key}"
        open_sec = next((s for s in _OPEN_SECTIONS if key == s or key.startswith(s + ".")), None)
        if key in _SECTIONS or open_sec is not None:
            if not isinstance(v, dict):
                if open_sec is not None and key != open_sec and key != open_sec + ".limits":
                    out[key] = _Val(v, file, shown, base)  # a settings field
                    continue
                _fail(file, shown, f"expected a table, got {v!r}", f"write [{shown}] with key = value lines")
            _flatten(v, key + ".", shown_prefix, file, base, out)
        elif key in _LEAVES:
            out[key] = _Val(v, file, shown, base)
        else:
            parent = prefix[:-1]
            known = sorted({x[len(prefix):].split(".")[0] for x in _LEAVES | _SECTIONS if x.startswith(prefix)}
                           if prefix else _TOP_LEAVES | {s for s in _SECTIONS if "." not in s})
            _fail(file, shown, "unknown key", f"remove it or use one of: {', '.join(known)}"
                  + (f" (in [{shown_prefix}{parent}])" if parent else ""))


class _Layers:
    """Merged view of the layers; ``get`` returns the winning value with its origin."""

    def __init__(self, vehicle_file: str):
        self.vals: dict[str, _Val] = {}
        self.vehicle_file = vehicle_file

    def add(self, layer: dict[str, _Val]):
        self.vals.update(layer)

    def get(self, key: str) -> _Val | None:
        return self.vals.get(key)

    def under(self, section: str) -> dict[str, _Val]:
        p = section + "."
        return {k[len(p):]: v for k, v in self.vals.items() if k.startswith(p)}

    # -- typed getters -----------------------------------------------------------------------------
    def missing(self, key: str, example: str):
        where = f" ([{key.rsplit('.', 1)[0]}])" if "." in key else ""
        also = "" if key == "name" else " or to the fleet file's [all]"
        _fail(self.vehicle_file, key, "missing",
              f"add {key.split('.')[-1]} = {example} to the vehicle file{where}{also}")

    def string(self, key: str, default: Any = _MISSING, example: str = '"..."') -> str:
        v = self.get(key)
        if v is None:
            if default is _MISSING:
                self.missing(key, example)
            return default
        if not isinstance(v.value, str) or not v.value:
            _fail(v.file, v.key, f"expected a non-empty string, got {v.value!r}",
                  f"write {v.key.split('.')[-1]} = {example}")
        return v.value

    def number(self, key: str, default: Any = _MISSING, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, unit: str = "", integer: bool = False) -> Any:
        v = self.get(key)
        if v is None:
            if default is _MISSING:
                self.missing(key, "<number>")
            return default
        x = v.value
        name = v.key.split(".")[-1]
        ok_type = isinstance(x, int) if integer else isinstance(x, (int, float))
        if isinstance(x, bool) or not ok_type or (isinstance(x, float) and not math.isfinite(x)):
            what = "an integer" if integer else "a finite number"
            _fail(v.file, v.key, f"expected {what}, got {x!r}", f"write {name} = <{what.split()[-1]}>")
        u = f" {unit}" if unit else ""
        if lo is not None and (x <= lo if lo_open else x < lo):
            _fail(v.file, v.key, f"{x} is below the minimum {lo:g}{u}" if not lo_open else
                  f"{x} must be above {lo:g}{u}", f"set {v.key} {'>' if lo_open else '>='} {lo:g}")
        if hi is not None and x > hi:
            _fail(v.file, v.key, f"{x} is above the maximum {hi:g}{u}", f"set {v.key} <= {hi:g}")
        return int(x) if integer else float(x)

    def boolean(self, key: str, default: bool) -> bool:
        v = self.get(key)
        if v is None:
            return default
        if not isinstance(v.value, bool):
            _fail(v.file, v.key, f"expected true/false, got {v.value!r}",
                  f"write {v.key.split('.')[-1]} = true or false")
        return v.value

    def choice(self, key: str, cls: type[enum.Enum], default: Any = _MISSING):
        v = self.get(key)
        if v is None:
            if default is _MISSING:
                self.missing(key, " | ".join(f'"{m.value}"' for m in cls))
            return default
        try:
            return cls(v.value)
        except (ValueError, TypeError):
            _fail(v.file, v.key, f"unknown value {v.value!r}",
                  f"use one of: {', '.join(repr(m.value) for m in cls)}")

    def vec3(self, key: str, what: str, default: Any = _MISSING) -> tuple[float, float, float]:
        v = self.get(key)
        if v is None:
            if default is _MISSING:
                self.missing(key, what)
            return default
        x = v.value
        good = (isinstance(x, list) and len(x) == 3 and all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in x))
        if not good:
            _fail(v.file, v.key, f"expected 3 finite numbers {what}, got {x!r}",
                  f"write {v.key.split('.')[-1]} = {what}")
        return (float(x[0]), float(x[1]), float(x[2]))

    def endpoints(self, key: str) -> tuple[str, ...]:
        v = self.get(key)
        if v is None:
            return ()
        if not isinstance(v.value, list) or not all(isinstance(e, str) for e in v.value):
            _fail(v.file, v.key, f"expected a list of endpoint strings, got {v.value!r}",
                  f'write {v.key.split(".")[-1]} = ["tcp/127.0.0.1:7447"]')
        from companion.onboard.zenoh_security import endpoint_problem

        for e in v.value:
            problem = endpoint_problem(e, listen=key.endswith(".listen"))
            if problem is not None:
                _fail(v.file, v.key, problem, 'write "<protocol>/<host>:<port>", e.g. "tls/192.168.10.2:7447"')
        return tuple(v.value)

    def names(self, key: str) -> tuple[str, ...]:
        v = self.get(key)
        if v is None:
            return ()
        if not isinstance(v.value, list) or not all(isinstance(e, str) and e for e in v.value) \
                or len(set(v.value)) != len(v.value):
            _fail(v.file, v.key, f"expected a list of distinct vehicle names, got {v.value!r}",
                  f'write {v.key.split(".")[-1]} = ["f1", "f2"]')
        return tuple(v.value)

    def path(self, key: str, default: Any = _MISSING) -> Path:
        v = self.get(key)
        if v is None:
            if default is _MISSING:
                self.missing(key, '"path/relative/to/this/file"')
            return default
        s = self.string(key)
        p = Path(os.path.expanduser(s))
        return (p if p.is_absolute() else v.base / p).resolve()


# ----------------------------------------------------------------------------------------------------
# loading


def _mavlink_security(L: "_Layers", url: str) -> dict:
    """The MAVLink address, endpoint pinning and signing keys, checked before anything opens."""
    from companion.onboard.endpoint import check_udp_host, parse_endpoint, parse_url

    v = L.get("mavlink.url")
    try:
        kind, host, port = parse_url(url)
    except ValueError:
        _fail(v.file, v.key, f"{url!r} is not a MAVLink address this companion can open",
              'use "udpin:HOST:PORT", "udpout:HOST:PORT", "tcp:HOST:PORT", "serial:/dev/ttyX:BAUD" or "/dev/ttyX" '
              '(with baud)')
    if kind in ("udpin", "udpout", "tcp"):
        problem = check_udp_host(kind, host, port)
        if problem:
            _fail(v.file, v.key, f"{url!r}: {problem}",
                  f'write "{kind}:<IPv4 address or resolvable name>:<port 1..65535>", e.g. "{kind}:127.0.0.1:14540"')
    endpoint = None
    ev = L.get("mavlink.autopilot_endpoint")
    if ev is not None:
        text = L.string("mavlink.autopilot_endpoint", example='"192.168.0.3:14580"')
        try:
            endpoint = parse_endpoint(text)
        except ValueError as exc:
            _fail(ev.file, ev.key, str(exc), 'write the autopilot\'s UDP address as "HOST:PORT", e.g. "10.41.10.2:14580"')
        if kind in ("serial", "tcp"):
            _fail(ev.file, ev.key, f"a {'serial' if kind == 'serial' else 'TCP'} link has no endpoint to pin "
                  "(it is one connection to the autopilot already)", "remove autopilot_endpoint")
    key_file = None
    kv = L.get("mavlink.signing_key_file")
    if kv is not None:
        key_file = L.path("mavlink.signing_key_file")
        from mavsign import KeyFileError, read_key
        try:
            read_key(key_file)
        except KeyFileError as exc:
            _fail(kv.file, kv.key, f"{_show(key_file)} {exc.problem}", exc.fix)
    require = L.boolean("mavlink.require_signing", True)
    rv = L.get("mavlink.require_signing")
    if rv is not None and key_file is None:
        _fail(rv.file, rv.key, "require_signing without a signing key", "set signing_key_file or remove require_signing")
    skew = L.number("mavlink.signing_max_skew_s", 60.0, lo=0.0, hi=3600.0, lo_open=True, unit="s")
    window = L.number("mavlink.signing_reorder_window_s", min(0.5, skew), lo=0.0, hi=min(10.0, skew), unit="s")
    if kind == "udpin" and host == "0.0.0.0" and endpoint is None and key_file is None:
        _fail(v.file, v.key, f"{url!r} listens on every interface, and nothing (no autopilot_endpoint, no "
              "signing_key_file) tells the autopilot from a stranger on any of those networks",
              "listen on the address of the interface the autopilot is on (e.g. \"udpin:10.41.10.1:14540\"), "
              "or set mavlink.autopilot_endpoint or mavlink.signing_key_file")
    return dict(url=url, autopilot_endpoint=endpoint, signing_key_file=key_file, require_signing=require,
                signing_max_skew_s=skew, signing_reorder_window_s=window)


def load_vehicle_config(path: str | Path, check_scenario: bool = True) -> VehicleConfig:
    """Load, layer and validate a vehicle file (and its fleet file).

    Parameters
    ----------
    path : str or Path
        The vehicle file.
    check_scenario : bool
        Also load the scenario and check that it exists, names this vehicle with the same role (and take
        the slot from it when the files give none).

    Raises
    ------
    ConfigError
    """
    vpath = Path(path)
    vfile = _show(vpath)
    vdoc = _read_toml(vpath, vfile, "vehicle file")

    ff = vdoc.pop("fleet_file", _MISSING)
    if ff is _MISSING:
        _fail(vfile, "fleet_file", "missing", 'add fleet_file = "fleet.toml" (path relative to this file)')
    if not isinstance(ff, str) or not ff:
        _fail(vfile, "fleet_file", f"expected a path string, got {ff!r}", 'write fleet_file = "fleet.toml"')
    fpath = (vpath.parent / ff) if not Path(ff).is_absolute() else Path(ff)
    ffile = _show(fpath)
    fdoc = _read_toml(fpath, ffile, "fleet file", referrer=(vfile, "fleet_file"))

    for k in fdoc:
        if k not in ("fleet", "all", "types"):
            _fail(ffile, k, "unknown table", "use [fleet], [all] and [types.<name>] only")
    meta = fdoc.get("fleet")
    if not isinstance(meta, dict):
        _fail(ffile, "fleet", "missing table", 'add [fleet] with name = "<fleet name>"')
    for k in meta:
        if k not in ("name", "description", "simulated"):
            _fail(ffile, f"fleet.{k}", "unknown key", "use name, description or simulated")
    simulated = meta.get("simulated", False)
    if not isinstance(simulated, bool):
        _fail(ffile, "fleet.simulated", f"expected true/false, got {simulated!r}",
              "write simulated = true only in fleets that fly a simulator")
    fleet = meta.get("name")
    if not isinstance(fleet, str) or not _NAME_RE.fullmatch(fleet):
        _fail(ffile, "fleet.name", f"expected 1-32 characters of A-Z a-z 0-9 _ -, got {fleet!r}",
              'write name = "my_fleet" (it becomes the Zenoh key prefix)')

    type_name = vdoc.pop("type", None)
    types = fdoc.get("types", {})
    if not isinstance(types, dict) or not all(isinstance(t, dict) for t in types.values()):
        _fail(ffile, "types", "expected tables [types.<name>]", "write each type as [types.<name>]")
    if type_name is not None:
        if not isinstance(type_name, str) or type_name not in types:
            _fail(vfile, "type", f"unknown vehicle type {type_name!r}",
                  f"use one of the fleet file's types: {', '.join(sorted(types)) or '(none defined)'}")

    all_t = fdoc.get("all", {})
    if not isinstance(all_t, dict):
        _fail(ffile, "all", "expected a table", "write [all] with key = value lines")
    layers = _Layers(vfile)
    for layer_doc, prefix in ((all_t, "all."), (types.get(type_name, {}), f"types.{type_name}.")):
        if "name" in layer_doc:
            _fail(ffile, prefix + "name", "a vehicle's name belongs in its vehicle file",
                  "move it to the vehicle file")
        flat: dict[str, _Val] = {}
        _flatten(layer_doc, "", prefix, ffile, fpath.parent, flat)
        layers.add(flat)
    flat = {}
    _flatten(vdoc, "", "", vfile, vpath.parent, flat)
    layers.add(flat)

    cfg = _build(layers, fleet, type_name, vpath, fpath, check_scenario)
    if simulated:
        from companion.onboard.fault_gate import check_simulated_link
        check_simulated_link(cfg.mavlink.url, ffile, layers.get("mavlink.url"))
    return dataclasses.replace(cfg, simulated=simulated)


def _build(L: _Layers, fleet: str, type_name: str | None, vpath: Path, fpath: Path,
           check_scenario: bool) -> VehicleConfig:
    name = L.string("name", example='"f1"')
    if not _NAME_RE.fullmatch(name):
        v = L.get("name")
        _fail(v.file, v.key, f"{name!r} is not 1-32 characters of A-Z a-z 0-9 _ -",
              "rename the vehicle (the name is a Zenoh key chunk)")
    role = L.choice("role", Role)
    slot_v = L.vec3("slot", "[p_m, q_m, r_m]", None)
    if slot_v is not None and role is Role.LEADER:
        v = L.get("slot")
        _fail(v.file, v.key, "the leader has no slot", "remove slot")
    home = L.vec3("home", "[x_north_m, y_east_m, alt_up_m]")
    scenario_path = L.path("scenario")

    url = L.string("mavlink.url", example='"udpin:127.0.0.1:14540"')
    mav_link = _mavlink_security(L, url)
    mav = MavlinkConfig(
        **mav_link,
        baud=L.number("mavlink.baud", 921600, lo=1200, integer=True),
        source_system=L.number("mavlink.source_system", 1, lo=1, hi=255, integer=True),
        source_component=L.number("mavlink.source_component", 191, lo=1, hi=255, integer=True),
        autopilot=L.choice("mavlink.autopilot", Autopilot, Autopilot.PX4),
        target_system=L.number("mavlink.target_system", None, lo=1, hi=255, integer=True),
        target_component=L.number("mavlink.target_component", 1, lo=0, hi=255, integer=True))

    fence = None
    if L.get("limits.geofence.min") is not None or L.get("limits.geofence.max") is not None:
        lo_c = L.vec3("limits.geofence.min", "[x_north_m, y_east_m, alt_up_m]")
        hi_c = L.vec3("limits.geofence.max", "[x_north_m, y_east_m, alt_up_m]")
        if any(a >= b for a, b in zip(lo_c, hi_c)):
            v = L.get("limits.geofence.max")
            _fail(v.file, v.key, f"max {list(hi_c)} must exceed min {list(lo_c)} in every axis",
                  "swap or correct the corners")
        a, b = cfg_to_ned(lo_c), cfg_to_ned(hi_c)
        fence = Geofence(tuple(map(float, (min(a[i], b[i]) for i in range(3)))),
                         tuple(map(float, (max(a[i], b[i]) for i in range(3)))))
    limits = LimitsConfig(
        v_xy_max_mps=L.number("limits.v_xy_max_mps", 3.0, lo=0, lo_open=True, hi=20, unit="m/s"),
        v_up_max_mps=L.number("limits.v_up_max_mps", 1.5, lo=0, lo_open=True, hi=10, unit="m/s"),
        v_down_max_mps=L.number("limits.v_down_max_mps", 1.0, lo=0, lo_open=True, hi=10, unit="m/s"),
        tilt_max_rad=math.radians(L.number("limits.tilt_max_deg", 30.0, lo=0, lo_open=True, hi=60,
                                           unit="deg")),
        yaw_rate_max_radps=math.radians(L.number("limits.yaw_rate_max_degps", 90.0, lo=0, lo_open=True,
                                                 hi=360, unit="deg/s")),
        geofence=fence)

    period = L.number("mpc.replan_period_s", None, lo=0, lo_open=True, hi=10, unit="s")
    mpc = MpcConfig(period, _overrides(L, "mpc.leader", "companion.core.leader:LeaderSettings"),
                    _overrides(L, "mpc.follower", "companion.core.follower:FollowerSettings"))

    stream = StreamConfig(
        rate_hz=L.number("stream.rate_hz", 60.0, lo=MIN_SETPOINT_RATE_HZ, hi=500, unit="Hz"),
        **{k: L.number(f"stream.{k}", d, lo=0) for k, d in
           (("kp_xy_1ps2", 1.0), ("kp_z_1ps2", 2.0), ("kv_xy_1ps", 2.0), ("kv_z_1ps", 3.0))})

    zmode = L.choice("zenoh.mode", ZenohMode, ZenohMode.PEER)
    zen = ZenohConfig(mode=zmode, listen=L.endpoints("zenoh.listen"), connect=L.endpoints("zenoh.connect"),
                      lease_ms=L.number("zenoh.lease_ms", 1000, lo=100, hi=60000, unit="ms", integer=True),
                      multicast=L.boolean("zenoh.multicast", False), gossip=L.boolean("zenoh.gossip", True),
                      shm=L.boolean("zenoh.shm", False), **_zenoh_security(L, name))
    if zmode is ZenohMode.CLIENT and not zen.connect:
        _fail(L.vehicle_file, "zenoh.connect", "a client needs a router to connect to",
              'add connect = ["tcp/<router>:7447"] or use mode = "peer"')

    to = {f.name: L.number(f"timeouts.{f.name}", f.default, lo=0, lo_open=True, hi=60, unit="s")
          for f in dataclasses.fields(TimeoutsConfig)}
    lk = L.get("timeouts.link_loss_s")
    if not 3.0 <= to["link_loss_s"] <= 5.0:
        _fail(lk.file, lk.key, f"{to['link_loss_s']} s is outside 3-5 s (MAVLink heartbeat loss)",
              "set timeouts.link_loss_s between 3 and 5")
    if not to["link_loss_s"] <= to["link_loss_max_s"] <= 10.0:
        v = L.get("timeouts.link_loss_max_s") or lk
        _fail(v.file, v.key, f"link_loss_max_s {to['link_loss_max_s']} s is outside link_loss_s "
              f"({to['link_loss_s']} s) to 10 s", "set timeouts.link_loss_max_s between link_loss_s and 10")
    if to["leader_lost_s"] < to["peer_stale_s"]:
        v = L.get("timeouts.leader_lost_s") or L.get("timeouts.peer_stale_s")
        _fail(v.file, v.key, f"leader_lost_s {to['leader_lost_s']} s is below peer_stale_s "
              f"{to['peer_stale_s']} s", "set timeouts.leader_lost_s >= timeouts.peer_stale_s")
    if not to["plan_heartbeat_s"] < min(to["leader_lost_s"], to["plan_stale_s"]):
        v = L.get("timeouts.plan_heartbeat_s") or L.get("timeouts.leader_lost_s") or L.get("timeouts.plan_stale_s")
        _fail(v.file, v.key, f"plan_heartbeat_s {to['plan_heartbeat_s']} s is not below leader_lost_s "
              f"{to['leader_lost_s']} s and plan_stale_s {to['plan_stale_s']} s (the others would take a long "
              "solve for a lost vehicle)", "set timeouts.plan_heartbeat_s below both")
    if period is not None and to["max_solve_s"] > period:
        v = L.get("timeouts.max_solve_s") or L.get("mpc.replan_period_s")
        _fail(v.file, v.key, f"max_solve_s {to['max_solve_s']} s exceeds the re-plan period {period} s",
              "set timeouts.max_solve_s <= mpc.replan_period_s")
    timeouts = TimeoutsConfig(**to)

    fs_defaults = FailsafeConfig()
    failsafe = FailsafeConfig(
        on_leader_lost=L.choice("failsafe.on_leader_lost", LeaderLostAction, fs_defaults.on_leader_lost),
        leader_lost_land_after_s=L.number("failsafe.leader_lost_land_after_s", 10.0, lo=0, unit="s"),
        on_link_loss=L.choice("failsafe.on_link_loss", LinkLossAction, fs_defaults.on_link_loss),
        autopilot_expectation=L.string("failsafe.autopilot_expectation", fs_defaults.autopilot_expectation),
        on_mpc_failure=L.choice("failsafe.on_mpc_failure", MpcFailureAction, fs_defaults.on_mpc_failure),
        mpc_tail_max_s=L.number("failsafe.mpc_tail_max_s", 2.0, lo=0, hi=60, unit="s"),
        mpc_hover_s=L.number("failsafe.mpc_hover_s", 5.0, lo=0, hi=600, unit="s"),
        mpc_escape_max_s=L.number("failsafe.mpc_escape_max_s", 15.0, lo=0, hi=600, unit="s"),
        on_peer_lost=L.choice("failsafe.on_peer_lost", PeerLostAction, fs_defaults.on_peer_lost),
        geofence_land_after_s=L.number("failsafe.geofence_land_after_s", 5.0, lo=0, hi=600, unit="s"),
        succession=L.names("failsafe.succession"),
        offboard_loss_actions=_loss_actions(L),
        set_autopilot_params=L.boolean("failsafe.set_autopilot_params", False),
        setpoint_loss_max_s=L.number("failsafe.setpoint_loss_max_s", 3.0, lo=0, lo_open=True, hi=10, unit="s"),
        gcs_loss_max_s=L.number("failsafe.gcs_loss_max_s", 5.0, lo=0, lo_open=True, hi=30, unit="s"),
        return_clearance_m=L.number("failsafe.return_clearance_m", 1.0, lo=0, hi=50, unit="m"))

    su_kw = {f.name: L.number(f"startup.{f.name}", f.default, lo=0, lo_open=True, hi=600,
                              unit="m/s" if f.name.endswith("_mps") else ("m" if f.name.endswith("_m") else "s"))
             for f in dataclasses.fields(StartupConfig)}
    startup = StartupConfig(**su_kw)
    if startup.leader_wait_s is not None:
        need = startup.follower_budget_s(mav.autopilot)
        if startup.leader_wait_s <= need:
            v = L.get("startup.leader_wait_s")
            _fail(v.file, v.key, f"{startup.leader_wait_s:g} s does not exceed a follower's start-up budget "
                  f"{need:g} s ({mav.autopilot.value}): the leader would start before its followers can be ready",
                  f"set startup.leader_wait_s > {need:g} or remove it (derived)")

    geodetic = _geodetic(L, home)
    for k, what in _LOST_FIXED.items():
        if (v := L.get(f"lost.{k}")) is not None:
            _fail(v.file, v.key, "not settable here", f"remove it: a lost peer's {k} is {what}")
    lost = _overrides(L, "lost", "companion.core.lost:LostLimits")

    level = L.string("logging.level", "INFO").upper()
    if level not in ("DEBUG", "INFO", "WARNING", "ERROR"):
        v = L.get("logging.level")
        _fail(v.file, v.key, f"unknown level {v.value!r}", 'use "DEBUG", "INFO", "WARNING" or "ERROR"')
    logcfg = LoggingConfig(run_dir=L.path("logging.run_dir", Path("runs") / fleet / name), level=level)

    slot = Slot(*slot_v) if slot_v is not None else None
    if check_scenario:
        slot = _check_against_scenario(L, scenario_path, name, role, slot, period, to["max_solve_s"])
        _check_planner_limits(L, scenario_path, role, limits, mpc)
    elif role is Role.FOLLOWER and slot is None:
        L.missing("slot", "[p_m, q_m, r_m]")

    return VehicleConfig(fleet=fleet, name=name, role=role, type=type_name, slot=slot, mavlink=mav,
                         home_cfg=home, scenario_path=scenario_path, limits=limits, mpc=mpc, stream=stream,
                         zenoh=zen, timeouts=timeouts, failsafe=failsafe, logging=logcfg,
                         files=(vpath, fpath), startup=startup, geodetic=geodetic, lost=lost)


def _geodetic(L: _Layers, home_cfg) -> object:
    """``[geodetic]``: the fleet's geodetic origin and the start tolerances, or None when absent."""
    from companion.onboard.frame_origin import GeoStartSettings

    o = L.get("geodetic.origin")
    tol_keys = [k for k in ("geodetic.start_tol_xy_m", "geodetic.start_tol_z_m") if L.get(k) is not None]
    if o is None:
        if tol_keys:
            v = L.get(tol_keys[0])
            _fail(v.file, v.key, "a start tolerance without a fleet origin",
                  "add origin = [lat_deg, lon_deg, alt_amsl_m] to [geodetic], or remove the tolerance")
        return None
    lat, lon, alt = L.vec3("geodetic.origin", "[lat_deg, lon_deg, alt_amsl_m]")
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and -500.0 <= alt <= 9000.0):
        _fail(o.file, o.key, f"[{lat}, {lon}, {alt}] is not a position on earth (latitude in (-90, 90), longitude "
              "in [-180, 180] degrees, altitude -500..9000 m AMSL)", "write origin = [lat_deg, lon_deg, alt_amsl_m] "
              "of the surveyed point the world frame starts from")
    dist = math.hypot(home_cfg[0], home_cfg[1])
    if dist > GEODETIC_MAX_RANGE_M:
        v = L.get("home")
        _fail(v.file, v.key, f"home is {dist:.0f} m from the fleet's geodetic origin ({o.file}: {o.key}); the "
              f"flat-earth frame is used within {GEODETIC_MAX_RANGE_M:g} m", "choose a fleet origin near the "
              "starts (every home within 1 km of it)")
    return GeoStartSettings(lat, lon, alt,
                            L.number("geodetic.start_tol_xy_m", 2.0, lo=0, lo_open=True, hi=100, unit="m"),
                            L.number("geodetic.start_tol_z_m", 5.0, lo=0, lo_open=True, hi=100, unit="m"),
                            source=f"{o.file}: {o.key}")


def _loss_actions(L: _Layers) -> tuple[OffboardLossAction, ...]:
    v = L.get("failsafe.offboard_loss_actions")
    if v is None:
        return (OffboardLossAction.LAND, OffboardLossAction.HOLD)
    ok = ("land", "hold", "return")
    if (not isinstance(v.value, list) or not v.value or not all(isinstance(x, str) for x in v.value)
            or any(x not in ok for x in v.value)):
        _fail(v.file, v.key, f"expected a non-empty list of {', '.join(ok)}, got {v.value!r}",
              'write offboard_loss_actions = ["land", "hold"]')
    return tuple(OffboardLossAction(x) for x in v.value)


def _zenoh_security(L: _Layers, name: str) -> dict[str, Any]:
    """The TLS / access-control / replay keys of ``[zenoh]``, checked (files read, not a socket opened)."""
    import time

    from companion.onboard.zenoh_security import TLS_PROTOCOLS, tls_file_problems

    keys = ("tls_ca", "tls_cert", "tls_key")
    given = {k: L.get(f"zenoh.{k}") for k in keys}
    paths = {k: L.path(f"zenoh.{k}") if given[k] is not None else None for k in keys}
    gen = f"create them with: python -m companion.ground.certs --out DIR --fleet FLEET --vehicles {name},..."
    if any(given.values()) and not all(given.values()):
        k = next(k for k in keys if given[k] is None)
        _fail(L.vehicle_file, f"zenoh.{k}", "missing (mutual TLS needs tls_ca, tls_cert and tls_key)",
              f"add {k} = \"path/to/{'ca.pem' if k == 'tls_ca' else name + ('.pem' if k == 'tls_cert' else '.key')}\""
              f" ({gen}) or remove the other tls_* keys")
    tls = all(given.values())
    eps = [(e, L.get(f"zenoh.{w}")) for w in ("listen", "connect") if L.get(f"zenoh.{w}") is not None
           for e in L.get(f"zenoh.{w}").value]
    for e, v in eps:
        proto = e.split("/", 1)[0]
        if proto in TLS_PROTOCOLS and not tls:
            _fail(v.file, v.key, f"{e!r} is a TLS endpoint but no certificates are configured",
                  f"set zenoh.tls_ca, zenoh.tls_cert and zenoh.tls_key ({gen}), or use tcp/")
        if tls and proto not in TLS_PROTOCOLS:
            _fail(v.file, v.key, f"{e!r} is not encrypted: it would let nodes without a certificate in",
                  f"write {'tls/' + e.split('/', 1)[1]!r} (every endpoint must be tls/ or quic/ with TLS on)")
    if tls:
        if L.get("zenoh.listen") is None:
            _fail(L.vehicle_file, "zenoh.listen", "missing (with TLS, Zenoh's default plain listener is off)",
                  'add listen = ["tls/<this vehicle\'s address>:<port>"] (port 0: any free port)')
        for k, problem, fix in tls_file_problems(paths["tls_ca"], paths["tls_cert"], paths["tls_key"], name,
                                                 time.time(), show=_show):
            _fail(given[k].file, given[k].key, problem, fix)
    acl = L.boolean("zenoh.access_control", False)
    if acl and not tls:
        v = L.get("zenoh.access_control")
        _fail(v.file, v.key, "access control identifies members by their TLS certificates, and none are set",
              f"set zenoh.tls_ca, zenoh.tls_cert and zenoh.tls_key ({gen}), or access_control = false")
    readers: tuple[str, ...] = ("monitor",)
    rv = L.get("zenoh.readers")
    if rv is not None:
        if not isinstance(rv.value, list) or not all(isinstance(r, str) and _NAME_RE.fullmatch(r) for r in rv.value):
            _fail(rv.file, rv.key, f"expected a list of certificate common names, got {rv.value!r}",
                  'write readers = ["monitor"]')
        if name in rv.value:
            _fail(rv.file, rv.key, f"this vehicle {name!r} cannot be a read-only reader", f"remove {name!r}")
        readers = tuple(rv.value)
    return {**paths, "tls_verify_name": L.boolean("zenoh.tls_verify_name", True), "access_control": acl,
            "readers": readers,
            "max_future_s": L.number("zenoh.max_future_s", 2.0, lo=0.05, hi=60, unit="s")}


def _check_against_scenario(L: _Layers, path: Path, name: str, role: Role, slot: Slot | None,
                            period_s: float | None, max_solve_s: float):
    from companion import scenario

    sv = L.get("scenario")
    if not path.is_file():
        _fail(sv.file, sv.key, f"scenario file {_show(path)} does not exist",
              f"give the path of a scenario file relative to {sv.file}")
    try:
        sc = scenario.load(path, check_settings=False)
    except ScenarioError as exc:
        _fail(sv.file, sv.key, f"the scenario is invalid ({exc})", "correct the scenario file")
    try:
        spec = sc.vehicle(name)
    except KeyError:
        v = L.get("name")
        _fail(v.file, v.key, f"no vehicle {name!r} in scenario {sc.name!r}",
              f"use one of: {', '.join(x.name for x in sc.vehicles)}")
    if spec.role is not role:
        v = L.get("role")
        _fail(v.file, v.key, f"{name!r} is a {spec.role.value} in scenario {sc.name!r}",
              f'write role = "{spec.role.value}"')
    succ = L.get("failsafe.succession")
    if succ is not None:
        followers = [v.name for v in sc.followers]
        bad = [n for n in succ.value if n not in followers]
        if bad:
            _fail(succ.file, succ.key, f"{bad} are not followers of scenario {sc.name!r}",
                  f"name followers only, in the order they take over: {followers}")
    if period_s is None:
        period_s = sc.leader_period_s if role is Role.LEADER else sc.follower_period_s
        if max_solve_s > period_s:
            v = L.get("timeouts.max_solve_s")
            where = (v.file, v.key) if v is not None else (L.vehicle_file, "timeouts.max_solve_s")
            _fail(*where, f"{max_solve_s} s (default) exceeds the scenario's {role.value} period {period_s} s"
                  if v is None else f"{max_solve_s} s exceeds the scenario's {role.value} period {period_s} s",
                  f"set timeouts.max_solve_s <= {period_s} or mpc.replan_period_s")
    return slot if slot is not None else spec.slot


def _check_planner_limits(L: _Layers, path: Path, role: Role, limits: LimitsConfig, mpc: MpcConfig) -> None:
    """Planner speeds above ``[limits]`` are refused (``companion/onboard/plan_limits.py``)."""
    from companion import scenario
    from companion.onboard.plan_limits import check_planner_within_limits

    sc = scenario.load(path, check_settings=False)
    sc_over, cfg_over = ((sc.leader_overrides, mpc.leader) if role is Role.LEADER
                         else (sc.follower_overrides, mpc.follower))
    check_planner_within_limits(L, _show(path), sc_over, role, limits, cfg_over)


def _overrides(L: _Layers, section: str, cls_path: str) -> Mapping[str, Any]:
    """Collect ``[mpc.leader]``-style overrides; check names (and values, if the planner imports)."""
    raw = L.under(section)
    mod, _, cls_name = cls_path.partition(":")
    try:
        cls = getattr(__import__(mod, fromlist=[cls_name]), cls_name)
    except (ImportError, AttributeError):  # planner module absent: keys are checked by the planner later
        log.info("%s not importable; [%s] names not checked", cls_path, section)
        cls = None
    names = {f.name: f for f in dataclasses.fields(cls)} if cls is not None else None
    out: dict[str, Any] = {}
    lim: dict[str, Any] = {}
    for k, v in raw.items():
        if k.startswith("limits."):
            sub = k.split(".", 1)[1]
            lim_fields = {f.name for f in dataclasses.fields(TransitionLimits)}
            if sub not in lim_fields:
                _fail(v.file, v.key, "unknown key", f"use one of: {', '.join(sorted(lim_fields))}")
            if isinstance(v.value, bool) or not isinstance(v.value, (int, float)):
                _fail(v.file, v.key, f"expected a number, got {v.value!r}", f"write {sub} = <number>")
            lim[sub] = float(v.value)
            continue
        if names is not None and k not in names:
            _fail(v.file, v.key, "unknown setting", f"use one of: {', '.join(sorted(names))}")
        val = tuple(v.value) if isinstance(v.value, list) else v.value
        if names is not None:
            d = names[k].default
            if isinstance(d, bool) != isinstance(val, bool) and (isinstance(d, bool) or isinstance(val, bool)):
                _fail(v.file, v.key, f"expected {'true/false' if isinstance(d, bool) else 'a value'}, "
                      f"got {val!r}", f"write {k} = {str(d).lower() if isinstance(d, bool) else d!r}")
            if isinstance(d, float) and isinstance(val, int) and not isinstance(val, bool):
                val = float(val)
            if isinstance(d, (int, float)) and not isinstance(d, bool) and not isinstance(val, (int, float)):
                _fail(v.file, v.key, f"expected a number, got {val!r}", f"write {k} = <number>")
            if isinstance(d, int) and not isinstance(d, bool) and isinstance(val, float):
                _fail(v.file, v.key, f"expected an integer, got {val!r}", f"write {k} = <integer>")
        out[k] = val
    if lim:
        try:
            out["limits"] = TransitionLimits(**lim)
        except (TypeError, ValueError) as exc:
            v = next(iter(L.under(section + ".limits").values()))
            _fail(v.file, f"{v.key.rsplit('.', 1)[0]}", f"invalid ({exc})", "correct the values")
    if cls is not None and out:
        first = next(iter(raw.values()))
        try:
            cls(**out)
        except (TypeError, ValueError) as exc:
            _fail(first.file, first.key.rsplit(".", 1)[0], f"invalid settings ({exc})", "correct the values")
    return MappingProxyType(out)


def _settings(cls, overrides: Mapping[str, Any], file: Path, key: str):
    try:
        return cls(**overrides)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{_show(file)}: {key}: invalid settings with the scenario's ({exc}); fix: "
                          "correct [mpc] or the scenario's [planner]") from exc


# ----------------------------------------------------------------------------------------------------
# writing SITL fleets


def _toml_value(x: Any) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, (int, float)):
        return repr(float(x)) if isinstance(x, float) else str(x)
    if isinstance(x, (str, Path)):
        return json.dumps(str(x))  # a JSON string is a valid TOML basic string for our paths and names
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_toml_value(e) for e in x) + "]"
    raise TypeError(f"cannot write {x!r} as TOML")


def _toml_doc(top: Mapping[str, Any], tables: Iterable[tuple[str, Mapping[str, Any]]], header: str) -> str:
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in top.items()]
    for name, t in tables:
        lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in t.items()]
    return "\n".join(lines) + "\n"


def sitl_fleet_name(sc: Scenario) -> str:
    """The fleet name ``fleet_configs_for_scenario`` uses by default: ``sitl_<scenario name>``, sanitised."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", f"sitl_{sc.name}")[:32]


def fleet_configs_for_scenario(sc: Scenario, out_dir: str | Path, port_base: int = 14540,
                               zenoh_endpoint: str = "tcp/127.0.0.1:7447", fleet_name: str | None = None,
                               lease_ms: int = 1000, run_dir: str | Path | None = None,
                               stream_rate_hz: float = 60.0, signing_key_dir: str | Path | None = None,
                               certs_dir: str | Path | None = None, autopilot: str = "px4") -> dict[str, Path]:
    """Write a fleet file and one vehicle file per scenario vehicle for a SITL run.

    Vehicle ``i`` (scenario order, MAVLink system id ``i + 1``) gets ``udpin:127.0.0.1:<port_base + i>``,
    ``source_system = target_system = i + 1``, and its scenario start as home. Zenoh: every vehicle is a
    peer on loopback with multicast scouting and shared memory off; the first vehicle listens on
    ``zenoh_endpoint`` (the rendezvous), the others listen on ``tcp/127.0.0.1:0`` and connect to it
    (gossip completes the mesh). The fleet file says ``[fleet] simulated = true``. With ``certs_dir`` (from ``companion.ground.certs.make_fleet_certs``, one
    ``<vehicle>.pem``/``.key`` per vehicle and ``ca.pem``) the fleet speaks mutual TLS with access control:
    ``zenoh_endpoint`` must then be a ``tls/`` endpoint and the others listen on ``tls/127.0.0.1:0``.

    Parameters
    ----------
    sc : Scenario
        A loaded scenario (``sc.path`` must be set).
    out_dir : path
        Created if needed; receives ``fleet.toml`` and ``<vehicle>.toml``.
    port_base : int
        UDP port of vehicle 0's MAVLink endpoint.
    zenoh_endpoint : str
        Rendezvous endpoint, e.g. ``tcp/127.0.0.1:7447``.
    fleet_name : str, optional
        Zenoh key prefix (default ``sitl_<scenario name>``).
    lease_ms : int
        Zenoh lease, ms.
    run_dir : path, optional
        Parent of the per-vehicle log directories (default ``<out_dir>/logs``).
    stream_rate_hz : float
        Setpoint rate, Hz.
    signing_key_dir : path, optional
        MAVLink 2 signing: vehicle with sysid N uses ``<signing_key_dir>/N.key`` (created beforehand,
        e.g. ``python -m mavsign create-dir``); None: unsigned links.
    certs_dir : path, optional
        The fleet's certificates: TLS + access control when given.
    autopilot : str
        ``mavlink.autopilot`` of every vehicle (``"px4"`` or ``"ardupilot"``).

    Returns
    -------
    dict
        ``{vehicle name: vehicle file path}`` (insertion order = scenario order).
    """
    if sc.path is None:
        raise ValueError("the scenario has no file path; load it from a file")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fleet = fleet_name or sitl_fleet_name(sc)
    logs = Path(run_dir) if run_dir is not None else out / "logs"
    certs = Path(certs_dir).resolve() if certs_dir is not None else None
    proto = zenoh_endpoint.split("/", 1)[0]
    secure = {"tls_ca": certs / "ca.pem", "access_control": True} if certs is not None else {}
    fleet_text = _toml_doc({}, [
        ("fleet", {"name": fleet, "description": f"SITL run of scenario {sc.name} (generated)",
                   "simulated": True}),
        ("all", {"scenario": Path(sc.path).resolve()}),
        ("all.mavlink", {"autopilot": Autopilot(autopilot).value, "source_component": 191}),
        ("all.stream", {"rate_hz": stream_rate_hz}),
        ("all.zenoh", {"mode": "peer", "lease_ms": lease_ms, "multicast": False, "gossip": True,
                       "shm": False, **secure}),
    ], "Generated by companion.onboard.config.fleet_configs_for_scenario; edits are overwritten.")
    (out / "fleet.toml").write_text(fleet_text)
    paths: dict[str, Path] = {}
    for i, v in enumerate(sc.vehicles):
        top: dict[str, Any] = {"fleet_file": "fleet.toml", "name": v.name, "role": v.role.value}
        if v.slot is not None:
            top["slot"] = [v.slot.p_m, v.slot.q_m, v.slot.r_m]
        top["home"] = [float(x) for x in ned_to_cfg(v.start_ned_m)]
        zen = ({"listen": [zenoh_endpoint]} if i == 0 else
               {"listen": [f"{proto}/127.0.0.1:0"], "connect": [zenoh_endpoint]})
        if certs is not None:
            zen.update(tls_cert=certs / f"{v.name}.pem", tls_key=certs / f"{v.name}.key")
        text = _toml_doc(top, [
            ("mavlink", {"url": f"udpin:127.0.0.1:{port_base + i}", "source_system": v.sysid,
                         "target_system": v.sysid,
                         **({"signing_key_file": (Path(signing_key_dir) / f"{v.sysid}.key").resolve()}
                            if signing_key_dir is not None else {})}),
            ("zenoh", zen),
            ("logging", {"run_dir": (logs / v.name).resolve()}),
        ], f"Vehicle {v.name} of scenario {sc.name} (generated).")
        p = out / f"{v.name}.toml"
        p.write_text(text)
        paths[v.name] = p
    log.info("wrote fleet %s (%d vehicles) to %s", fleet, len(paths), out)
    return paths


def load_fleet_dir(directory: str | Path, check_scenario: bool = True) -> dict[str, VehicleConfig]:
    """Load every vehicle file (``*.toml`` except ``fleet.toml``) of a fleet directory, by name."""
    d = Path(directory)
    cfgs = [load_vehicle_config(p, check_scenario) for p in sorted(d.glob("*.toml")) if p.name != "fleet.toml"]
    return {c.name: c for c in cfgs}
