"""Inter-vehicle payload codecs: exact round trips, versioning, and no exception but MessageError."""
from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest

from companion.core.elements import Element, Trajectory
from companion.onboard.messages import (MAGIC, PLAN_MAX_ELEMENTS, VERSION, Failsafe, FlightMode, MessageError, MsgKind, Phase,
                                PlanMsg, StateMsg, StatusMsg, decode, peek_kind)
from companion.core.results import SolveStatus
from companion.scenario import Role


def _state(**kw):
    base = dict(vehicle="f1", t_s=1_700_000_000.125, pos_ned_m=(1.5, -2.25, -3.0),
                vel_ned_mps=(0.5, 0.0, -0.1), yaw_rad=0.3, role=Role.FOLLOWER, mode=FlightMode.OFFBOARD,
                armed=True, phase=Phase.FORMATION)
    base.update(kw)
    return StateMsg(**base)


def _traj():
    return Trajectory(1_700_000_000.5, (0.0, 0.0, -2.5), 0.1,
                      (Element(1.0, 0.0, 0.0, 1.0), Element(1.2, 0.2, 0.3, 2.0), Element(0.0, 0.0, 0.0, 1.0)),
                      v0_tau_mps=0.0, v0_nu_mps=0.0)


def _status(**kw):
    base = dict(vehicle="leader", t_s=1_700_000_001.0, phase=Phase.HOLD, failsafe=Failsafe.MPC_HOVER,
                solve_ms=42.5, solve_status=SolveStatus.FALLBACK, link_age_s=0.02, setpoint_rate_hz=50.2,
                overruns=3, detail="solves failing since t=12.0")
    base.update(kw)
    return StatusMsg(**base)


def test_state_round_trips_exactly_and_is_compact():
    s = _state(pos_ned_m=np.array([1.0, 2.0, -3.0]))
    b = s.encode()
    assert b[:2] == MAGIC and b[2] == VERSION and b[3] == MsgKind.STATE
    assert len(b) == 77 + len("f1")
    back = StateMsg.decode(b)
    assert back == s and back.pos_ned_m == (1.0, 2.0, -3.0) and isinstance(back.pos_ned_m, tuple)
    for role in Role:
        for mode in FlightMode:
            for phase in Phase:
                m = _state(role=role, mode=mode, phase=phase, armed=False)
                assert StateMsg.decode(m.encode()) == m


def test_plan_round_trips_and_carries_the_absolute_trajectory():
    tr = _traj()
    p = PlanMsg.from_trajectory("leader", 1_700_000_000.4, 17, tr)
    back = decode(p.encode())
    assert isinstance(back, PlanMsg) and back == p and back.seq == 17
    assert back.trajectory.t0_s == tr.t0_s
    for t in (tr.t0_s, tr.t0_s + 1.7, tr.t_end_s):
        np.testing.assert_array_equal(back.trajectory.sample(t).pos_ned_m, tr.sample(t).pos_ned_m)


def test_status_round_trips_including_optional_fields():
    for s in (_status(), _status(solve_ms=None, solve_status=None, link_age_s=None, detail="")):
        back = decode(s.encode())
        assert back == s
    assert peek_kind(_status().encode()) == (MsgKind.STATUS, "leader")


@pytest.mark.parametrize("bad", [
    dict(vehicle=""), dict(vehicle="a/b"), dict(vehicle="x" * 33), dict(vehicle="f*"),
    dict(t_s=math.nan), dict(pos_ned_m=(0.0, math.inf, 0.0)), dict(pos_ned_m=(1.0, 2.0)),
    dict(vel_ned_mps="abc"), dict(yaw_rad="1"), dict(armed=1), dict(role="leader"), dict(phase=None),
], ids=lambda d: next(iter(d)) + "=" + repr(next(iter(d.values())))[:12])
def test_state_refuses_bad_values_at_construction(bad):
    with pytest.raises(MessageError):
        _state(**bad)


def test_plan_refuses_bad_trajectory_and_seq():
    good = _traj().to_bytes()
    with pytest.raises(MessageError):
        PlanMsg("leader", 1.0, -1, good)
    with pytest.raises(MessageError):
        PlanMsg("leader", 1.0, 2**32, good)
    with pytest.raises(MessageError):
        PlanMsg("leader", 1.0, 0, good[:-3])
    with pytest.raises(MessageError):
        PlanMsg("leader", 1.0, 0, b"TRJ\x09" + good[4:])  # unknown trajectory version
    many = Trajectory(0.0, (0.0, 0.0, -1.0), 0.0, (Element(1.0, 0.0, 0.0, 0.1),) * (PLAN_MAX_ELEMENTS + 1))
    with pytest.raises(MessageError, match="exceeds"):
        PlanMsg.from_trajectory("leader", 1.0, 0, many)
    ok = Trajectory(0.0, (0.0, 0.0, -1.0), 0.0, (Element(1.0, 0.0, 0.0, 0.1),) * PLAN_MAX_ELEMENTS)
    assert len(decode(PlanMsg.from_trajectory("leader", 1.0, 0, ok).encode()).trajectory.elements) == 4096


def test_status_refuses_unknown_fields_enums_and_non_finite_json():
    env = _status().encode()[:4 + 4 + 1 + len("leader")]

    def body(doc):
        return env + json.dumps(doc).encode()

    ok = {"t_s": 1.0, "phase": "hold"}
    assert decode(body(ok)).phase is Phase.HOLD
    for doc in ({**ok, "typo": 1}, {**ok, "phase": "dancing"}, {**ok, "failsafe": 3}, {"t_s": 1.0},
                {**ok, "solve_ms": -1.0}, {**ok, "overruns": 1.5}, {**ok, "t_s": 10**400}, [1, 2],
                {**ok, "detail": ["x"]}, {**ok, "setpoint_rate_hz": "50"}):
        with pytest.raises(MessageError):
            decode(body(doc))
    with pytest.raises(MessageError):
        decode(env + b'{"t_s": NaN, "phase": "hold"}')
    with pytest.raises(MessageError):
        decode(env + b'{"t_s": 1.0, "phase": "hold"')
    with pytest.raises(MessageError):
        decode(env + b"[" * 100_000)


def test_envelope_rejects_other_versions_kinds_and_kind_mismatch():
    b = bytearray(_state().encode())
    b[2] = VERSION + 1
    with pytest.raises(MessageError, match="version"):
        decode(bytes(b))
    b[2] = VERSION
    b[3] = 9
    with pytest.raises(MessageError, match="kind"):
        decode(bytes(b))
    with pytest.raises(MessageError, match="expected a plan"):
        PlanMsg.decode(_state().encode())
    with pytest.raises(MessageError):
        decode(_state().encode() + b"\x00")  # trailing byte
    with pytest.raises(MessageError):
        decode("not bytes")  # type: ignore[arg-type]


def test_fuzz_random_truncated_and_bit_flipped_payloads_only_raise_message_error():
    rng = random.Random(1234)
    goods = [_state().encode(), PlanMsg.from_trajectory("leader", 1.0, 3, _traj()).encode(),
             _status().encode()]
    cases: list[bytes] = [b"", b"F", b"FM", b"FM\x01"]
    cases += [bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 300))) for _ in range(2000)]
    cases += [MAGIC + bytes([VERSION]) + bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 200)))
              for _ in range(2000)]
    for g in goods:
        cases += [g[:n] for n in range(len(g))]
        for _ in range(1500):
            b = bytearray(g)
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            cases.append(bytes(b))
    decoded = 0
    for c in cases:
        try:
            m = decode(c)
        except MessageError:
            continue
        decoded += 1
        # whatever survives a bit flip is a fully valid message that re-encodes to the same bytes
        assert decode(m.encode()) == m
    assert decoded < len(cases)


def test_publication_sequence_numbers_and_drop_counters_round_trip():
    """Version 2: every envelope carries the sender's publication number; the status carries drops."""
    s = _state()
    b = s.encode(pub_seq=77)
    assert b[2] == VERSION == 2
    m = decode(b)
    assert m.pub_seq == 77 and decode(s.encode()).pub_seq == 0
    assert m == StateMsg(**{**s.__dict__, "pub_seq": 77})
    p = PlanMsg.from_trajectory("leader", 1.0, 3, _traj())
    assert decode(p.encode(pub_seq=2**32 - 1)).pub_seq == 2**32 - 1
    st = _status(drops={"zenoh_replayed": 3, "zenoh_malformed": 0})
    assert st.drops == (("zenoh_malformed", 0), ("zenoh_replayed", 3))
    back = decode(st.encode(pub_seq=5))
    assert back.drops_dict == {"zenoh_replayed": 3, "zenoh_malformed": 0} and back.pub_seq == 5
    for bad in ({"Bad-Reason": 1}, {"x": -1}, {"x": 1.5}, {"x": True}, {f"r{i}": 1 for i in range(33)}):
        with pytest.raises(MessageError):
            _status(drops=bad)
    with pytest.raises(MessageError):
        s.encode(pub_seq=2**32)
    with pytest.raises(MessageError):
        _state(pub_seq=-1)


def test_a_version_1_payload_is_refused_with_its_version_named():
    v1 = b"FM\x01\x01\x02f1" + bytes(73)  # the old envelope had no sequence number
    with pytest.raises(MessageError, match="version 1 unsupported"):
        decode(v1)


def test_status_carries_the_autopilots_loss_behaviour_and_rejects_bad_values():
    from companion.core.lost import LossAction

    m = _status(loss_action=LossAction.RETURN, return_alt_m=5.0, home_ned_m=(1.0, -2.0, 0.0))
    assert StatusMsg.decode(m.encode()) == m
    assert StatusMsg.decode(_status().encode()).loss_action is LossAction.UNKNOWN   # default: not known
    timed = _status(loss_action=LossAction.LAND, loss_after_s=2.0)
    assert StatusMsg.decode(timed.encode()).loss_after_s == 2.0
    assert StatusMsg.decode(_status().encode()).loss_after_s is None                 # default: not known
    for bad in (dict(loss_action="return"), dict(return_alt_m=-1.0), dict(home_ned_m=(1.0, 2.0)),
                dict(loss_after_s=-0.5), dict(loss_after_s=float("nan")), dict(loss_after_s=1e9)):
        with pytest.raises(MessageError):
            _status(**bad)
    raw = m.encode().replace(b'"return"', b'"teleport"')
    with pytest.raises(MessageError, match="loss_action"):
        StatusMsg.decode(raw)
