"""FRI 1.15: the wire encoding, and the real driver (`devices.fri.FRIRobot`) end to end over
UDP on 127.0.0.1 against the simulated KUKA controller (`sim_backends.standins.fri`).

Timing: the assertions are about what was sent and received (recorded by the stand-in), never
about wall-clock deadlines; waits poll a condition with a generous timeout.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest

from devices.fri.driver import FRIRobot
from devices.fri.kinematics import HOME, IIWA14, IiwaKinematics
from devices.fri.protocol import (
    COMMAND_MESSAGE_ID,
    MONITORING_MESSAGE_ID,
    ClientCommandMode,
    CommandMessage,
    ConnectionQuality,
    FRIDecodeError,
    Header,
    MonitoringMessage,
    SessionState,
    decode_command,
    decode_monitoring,
    encode_command,
    encode_monitoring,
)
from devices.interfaces import DeviceError
from sim_backends.standins.fri import SimKukaController

S = SessionState
Q = ConnectionQuality
KIN = IiwaKinematics("iiwa14")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(cond, timeout: float = 5.0, step: float = 0.005) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


@contextlib.contextmanager
def pair(period_ms: int = 1, sim_kw: dict | None = None, **robot_kw):
    """A started simulated controller and an opened driver on a free port; both closed at
    the end (the driver first, as the slave service would)."""
    port = free_port()
    sim = SimKukaController(client_port=port, send_period_ms=period_ms, **(sim_kw or {}))
    robot = FRIRobot(port=port, **robot_kw)
    sim.start()
    try:
        robot.open()
        try:
            yield sim, robot
        finally:
            robot.close()
    finally:
        sim.close()
    assert sim.error is None, sim.error


def monitoring(
    seq: int,
    state: SessionState = S.MONITORING_READY,
    quality: ConnectionQuality = Q.EXCELLENT,
    q=HOME,
) -> MonitoringMessage:
    return MonitoringMessage(
        Header(MONITORING_MESSAGE_ID, seq, 0),
        session_state=state,
        quality=quality,
        send_period_ms=1,
        receive_multiplier=1,
        number_of_joints=7,
        measured_joint_position=tuple(q),
        measured_torque=(0.5,) * 7,
        commanded_joint_position=tuple(q),
        commanded_torque=(0.0,) * 7,
        external_torque=(0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7),
        timestamp=(12, 345_000_000),
        ipo_joint_position=tuple(q),
        client_command_mode=ClientCommandMode.POSITION,
        overlay_type=1,
    )


def commands(answers) -> np.ndarray:
    return np.array([a.joints for a in answers if a.joints is not None])


# ------------------------------------------------------------------ the wire


def test_monitoring_round_trip():
    m = monitoring(77, S.COMMANDING_ACTIVE, Q.GOOD)
    data = encode_monitoring(m)
    assert len(data) <= 1500
    d = decode_monitoring(data)
    d.end_of_message = m.end_of_message = None
    assert d == m


def test_command_round_trip_and_header_only():
    c = CommandMessage(Header(COMMAND_MESSAGE_ID, 5, 4), joint_position=tuple(HOME))
    d = decode_command(encode_command(c))
    assert d.header == c.header and d.joint_position == tuple(HOME)
    h = decode_command(encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, 6, 9))))
    assert h.joint_position is None and h.header.reflected_sequence_counter == 9
    with pytest.raises(FRIDecodeError, match="message identifier"):
        decode_monitoring(encode_command(c))


def _unknown_fields() -> bytes:
    # field 9 varint, field 10 fixed64, field 11 length-delimited, field 12 fixed32
    return (
        bytes([9 << 3 | 0, 0x96, 0x01])
        + bytes([10 << 3 | 1])
        + b"\x00" * 8
        + bytes([11 << 3 | 2, 3])
        + b"abc"
        + bytes([12 << 3 | 5])
        + b"\x01\x02\x03\x04"
    )


def test_decode_skips_unknown_fields_and_accepts_packed_doubles():
    data = encode_monitoring(monitoring(3))
    d = decode_monitoring(_unknown_fields() + data + _unknown_fields())
    assert d.measured_joint_position == tuple(HOME)
    # a command whose joint values are packed and carry an unknown field
    body = struct.pack("<7d", *HOME)
    jv = bytes([1 << 3 | 2, len(body)]) + body + _unknown_fields()
    cd = bytes([1 << 3 | 2, len(jv)]) + jv
    hdr = bytes([1 << 3 | 0]) + bytes([0x81, 0x80, 0x0D]) + bytes([2 << 3 | 0, 1])
    msg = bytes([1 << 3 | 2, len(hdr)]) + hdr + bytes([2 << 3 | 2, len(cd)]) + cd
    assert COMMAND_MESSAGE_ID == 0x34001 and decode_command(msg).joint_position == tuple(HOME)


def test_truncated_input_is_rejected_with_a_clear_error():
    data = encode_monitoring(monitoring(3, S.COMMANDING_ACTIVE))
    complete = 0
    for n in range(len(data)):
        try:
            m = decode_monitoring(data[:n])
        except FRIDecodeError as e:
            assert str(e) and "\n" not in str(e)
            continue
        # a cut exactly between two top-level fields is a shorter valid protobuf message;
        # the missing end-of-message field shows it is not the whole datagram
        assert m.end_of_message is None
        complete += 1
    assert complete < 6
    with pytest.raises(FRIDecodeError, match="truncated"):
        decode_monitoring(data[:40])
    with pytest.raises(FRIDecodeError, match="header"):
        decode_monitoring(b"")
    with pytest.raises(FRIDecodeError, match="wire type"):
        decode_monitoring(bytes([1 << 3 | 3]))
    with pytest.raises(FRIDecodeError, match="exceeds"):
        decode_monitoring(data + bytes([11 << 3 | 2, 0]) * 800)


# ------------------------------------------------------------------ protocol rules (by hand)


def test_answers_follow_the_session_rules_message_by_message():
    """A hand-driven controller socket: one message, one check; no timing involved."""
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ctl:
        ctl.bind(("127.0.0.1", 0))
        robot = FRIRobot(port=port)
        opener = threading.Thread(target=robot.open)
        opener.start()
        seq = 0
        while opener.is_alive():  # IDLE messages until the driver is listening
            seq += 1
            ctl.sendto(encode_monitoring(monitoring(seq, S.IDLE)), ("127.0.0.1", port))
            opener.join(0.01)
        try:
            assert wait_until(lambda: robot.status()["packets"] >= 1)
            time.sleep(0.05)
            s0 = robot.status()

            def exchange(m, expect_answer=True):
                ctl.sendto(m if isinstance(m, bytes) else encode_monitoring(m), ("127.0.0.1", port))
                ctl.settimeout(1.0 if expect_answer else 0.1)
                if not expect_answer:
                    with pytest.raises(TimeoutError):
                        ctl.recvfrom(2048)
                    return None
                return decode_command(ctl.recvfrom(2048)[0])

            exchange(monitoring(seq + 1, S.IDLE), expect_answer=False)
            for k, st in ((2, S.MONITORING_WAIT), (3, S.MONITORING_READY), (4, S.COMMANDING_WAIT)):
                a = exchange(monitoring(seq + k, st))
                assert a.joint_position is None
                assert a.header.reflected_sequence_counter == seq + k
                assert robot.status()["session_state"] == st.name
                assert not robot.status()["commanding"]
            a = exchange(monitoring(seq + 5, S.COMMANDING_ACTIVE))
            assert a.joint_position == pytest.approx(tuple(HOME), abs=1e-12)
            assert robot.status()["commanding"]
            exchange(b"\x0a\x05garbage", expect_answer=False)  # malformed: not answered
            exchange(monitoring(seq + 5, S.COMMANDING_ACTIVE), expect_answer=False)  # again
            a = exchange(monitoring(seq + 10, S.COMMANDING_ACTIVE, Q.FAIR))
            assert a.joint_position is not None
            assert a.header.reflected_sequence_counter == seq + 10
            st = robot.status()
            assert not st["commanding"] and "FAIR" in st["reason_not_commanding"]
            delta = {
                k: st[k] - s0[k]
                for k in (
                    "dropped",
                    "stale",
                    "rejected",
                    "packets",
                    "answers",
                    "header_only",
                    "commands",
                )
            }
            assert delta == {
                "dropped": 4,
                "stale": 1,
                "rejected": 1,
                "packets": 6,
                "answers": 5,
                "header_only": 3,
                "commands": 2,
            }
            assert robot.external_torque() == (0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7)
        finally:
            robot.close()
            robot.close()  # safe twice


# ------------------------------------------------------------------ end to end


@pytest.mark.parametrize("period_ms", [1, 5])
def test_walks_every_session_state(period_ms):
    dwell = max(0.05, 20 * period_ms * 1e-3)
    seen: set = set()
    with pair(period_ms, {"dwell_s": (dwell,) * 4}) as (sim, robot):

        def snapshot():
            st = robot.status()
            seen.add((st["session_state"], st["commanding"], st["reason_not_commanding"]))
            return len(sim.answers_of(S.COMMANDING_ACTIVE)) >= 40

        assert wait_until(snapshot, timeout=10.0, step=period_ms * 1e-3)
        st = robot.status()
        assert st["send_period_ms"] == period_ms and st["dropped"] == 0
    assert sim.sent["IDLE"] > 0 and sim.answers_of(S.IDLE) == []  # nothing in IDLE
    for s in (S.MONITORING_WAIT, S.MONITORING_READY, S.COMMANDING_WAIT):
        answers = sim.answers_of(s)
        assert answers and all(a.kind == "header" for a in answers), s
        assert len(answers) >= sim.sent[s.name] - 2  # every message answered
    active = sim.answers_of(S.COMMANDING_ACTIVE)
    assert all(a.kind == "command" for a in active)
    reflected = [a.reflected for a in sim.answers_of()]
    assert len(set(reflected)) == len(reflected)  # one answer per message
    assert sim.violations == []
    # what status() said in each state (sampled, so not every state need have been seen)
    assert ("COMMANDING_ACTIVE", True, None) in seen and len(seen) >= 3
    for state, on, reason in seen:
        if state == "COMMANDING_ACTIVE":
            assert (on, reason) == (True, None)
        else:
            assert (on, reason) == (False, f"session state {state}")


def test_dropped_packets_are_counted_and_commanding_goes_on():
    with pair(1, {"dwell_s": None, "initial_state": S.COMMANDING_ACTIVE}) as (sim, robot):
        p0 = np.array(robot.position())
        sim.drop_every(7)
        robot.command(tuple(p0 + (0.0, 0.01, 0.0)))
        assert wait_until(lambda: sim.dropped >= 30)
        sim.drop_every(0)
        n = robot.status()["packets"]
        assert wait_until(lambda: robot.status()["packets"] > n + 20)
        st = robot.status()
        assert st["dropped"] == sim.dropped
        assert st["commanding"]
    assert sim.violations == []


def test_quality_drop_freezes_the_command_and_resumes():
    with pair(1, {"dwell_s": None, "initial_state": S.COMMANDING_ACTIVE}, max_cart_speed=0.05) as (
        sim,
        robot,
    ):
        p0 = np.array(robot.position())
        target = p0 + (0.02, 0.0, -0.01)
        robot.command(tuple(target))
        assert wait_until(lambda: len(sim.answers_of(S.COMMANDING_ACTIVE)) > 100)
        sim.set_quality(Q.FAIR)
        assert wait_until(lambda: not robot.status()["commanding"])
        st = robot.status()
        assert st["quality"] == "FAIR"
        assert st["reason_not_commanding"] == "connection quality FAIR (below GOOD)"
        assert wait_until(lambda: len([a for a in sim.answers_of() if a.quality is Q.FAIR]) > 50)
        sim.set_quality(Q.GOOD)
        assert wait_until(
            lambda: np.linalg.norm(np.array(sim.tool_position()) - target) < 1e-4, timeout=10.0
        )
        assert robot.status()["commanding"]
    answers = sim.answers_of(S.COMMANDING_ACTIVE)
    i_fair = next(i for i, a in enumerate(answers) if a.quality is Q.FAIR)
    i_back = next(i for i, a in enumerate(answers) if i > i_fair and a.quality is Q.GOOD)
    before = commands(answers[:i_fair])
    during = commands(answers[i_fair:i_back])
    after = commands(answers[i_back:])
    assert len(during) > 50
    assert np.all(during == before[-1])  # held: not one bit changed
    assert np.any(after[-1] != before[-1])  # and moving again afterwards
    assert np.any(np.diff(before, axis=0) != 0.0)  # it was moving before
    assert sim.violations == []


@pytest.mark.parametrize("period_ms,qd_deg", [(1, None), (5, 30.0)])
def test_position_and_velocity_limits_are_never_exceeded(period_ms, qd_deg):
    lo = HOME - np.radians(8.0)
    hi = HOME + np.radians(8.0)
    qd = IIWA14.qd_max if qd_deg is None else np.full(7, math.radians(qd_deg))
    with pair(
        period_ms,
        {"dwell_s": None, "initial_state": S.COMMANDING_ACTIVE},
        q_min=lo,
        q_max=hi,
        qd_max=qd,
        max_cart_speed=None,
    ) as (sim, robot):
        far = np.array(robot.position()) + (0.8, 0.6, -0.6)  # well out of reach
        robot.command(tuple(far))
        n = 250 if period_ms == 1 else 100
        assert wait_until(lambda: len(sim.answers_of(S.COMMANDING_ACTIVE)) > n, timeout=10.0)
        st = robot.status()
    q = np.vstack([HOME, commands(sim.answers_of(S.COMMANDING_ACTIVE))])
    assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
    step = qd * period_ms * 1e-3
    assert np.all(np.abs(np.diff(q, axis=0)) <= step * (1 + 1e-9) + 1e-15)
    assert st["velocity_limited"] > 0  # the limits were actually in play
    assert np.any(np.isclose(q[-1], lo, atol=1e-12) | np.isclose(q[-1], hi, atol=1e-12))
    assert sim.violations == []


def test_cartesian_tracking_keeps_orientation_and_reports_external_torque():
    f_env = (0.0, 0.0, 4.0)  # the object pushes the tool up with 4 N
    with pair(
        1, {"dwell_s": (0.02,) * 4, "env_force": lambda p, v: f_env}, origin=(0.5, 0.0, 0.6)
    ) as (sim, robot):
        assert wait_until(lambda: robot.status()["commanding"])
        x0 = np.array(robot.position())
        _, R0 = KIN.fk(robot.joint_positions())
        target = x0 + (0.03, -0.02, 0.015)
        robot.command(tuple(target))
        speeds = []
        assert wait_until(
            lambda: (
                speeds.append(np.linalg.norm(robot.velocity()))
                or np.linalg.norm(np.array(sim.tool_position()) - (target + robot.origin)) < 1e-4
            ),
            timeout=10.0,
        )
        assert wait_until(lambda: np.linalg.norm(np.array(robot.position()) - target) < 1e-4)
        assert max(speeds) > 0.02
        _, R1 = KIN.fk(robot.joint_positions())
        assert np.linalg.norm(R1 - R0) < 1e-6
        p, _, J = KIN.fk_jacobian(robot.joint_positions())
        np.testing.assert_allclose(robot.external_torque(), J[:3].T @ f_env, atol=1e-3)
        robot.hold()
        assert wait_until(lambda: np.linalg.norm(robot.velocity()) < 1e-3)
    assert sim.violations == []


def test_receive_multiplier_and_torque_mode():
    sim_kw = {"dwell_s": None, "initial_state": S.COMMANDING_ACTIVE, "receive_multiplier": 2}
    with pair(2, sim_kw) as (sim, robot):
        robot.command(tuple(np.array(robot.position()) + (0.0, 0.0, 0.05)))
        assert wait_until(lambda: len(sim.answers_of()) > 40)
    gaps = np.diff([a.reflected for a in sim.answers_of()])
    assert np.all(gaps == 2)  # every second message answered
    assert sim.violations == []  # steps limited over 2 periods, checked by the controller

    with pair(
        1,
        {
            "dwell_s": None,
            "initial_state": S.COMMANDING_ACTIVE,
            "command_mode": ClientCommandMode.TORQUE,
        },
    ) as (sim, robot):
        robot.command(tuple(np.array(robot.position()) + (0.0, 0.0, 0.05)))
        assert wait_until(lambda: len(sim.answers_of()) > 20)
        st = robot.status()
        assert not st["commanding"] and "TORQUE" in st["reason_not_commanding"]
    q = commands(sim.answers_of())
    assert np.all(q == HOME)


def test_close_holds_then_goes_quiet_and_frees_the_port():
    with pair(1, {"dwell_s": None, "initial_state": S.COMMANDING_ACTIVE}) as (sim, robot):
        robot.command(tuple(np.array(robot.position()) + (0.0, 0.05, 0.0)))
        assert wait_until(lambda: len(sim.answers_of()) > 50)
        robot.close()
        time.sleep(0.02)  # let the answers in flight arrive
        n = len(sim.answers_of())
        last = commands(sim.answers_of())[-1]
        time.sleep(0.05)
        assert len(sim.answers_of()) == n  # nothing after close
        assert robot.status()["reason_not_commanding"] == "closing"
        np.testing.assert_allclose(sim.set_point(), last)  # the robot holds the last command
        robot.close()
        again = FRIRobot(port=robot.port, start_timeout_s=0.5)
        again.open()  # the port is free again
        again.close()


def test_silent_controller_surfaces_in_poll():
    with pair(1, silence_timeout_s=0.2) as (sim, robot):
        robot.poll(0)
        sim.close()
        assert wait_until(lambda: robot.status()["last_message_age_s"] > 0.3)
        with pytest.raises(DeviceError, match="silent"):
            robot.poll(0)


# ------------------------------------------------------------------ failures at open


def test_no_controller_gives_a_one_line_device_error():
    port = free_port()
    robot = FRIRobot(port=port, start_timeout_s=0.3)
    with pytest.raises(DeviceError) as e:
        robot.open()
    assert str(e.value) == f"no FRI controller message on 127.0.0.1:{port} within 0.3 s"
    robot.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # released


def test_busy_port_gives_a_clear_device_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        robot = FRIRobot(port=s.getsockname()[1], start_timeout_s=0.3)
        with pytest.raises(DeviceError, match="busy") as e:
            robot.open()
        assert "\n" not in str(e.value)


def test_messages_from_another_host_are_ignored():
    port = free_port()
    with SimKukaController(client_port=port) as sim:
        # controller_host only filters: nothing is ever sent to it
        robot = FRIRobot(controller_host="127.0.0.9", port=port, start_timeout_s=0.3)
        with pytest.raises(DeviceError, match="ignored .* datagrams from senders other than"):
            robot.open()
    assert sim.answers_of() == []


def test_bad_arguments():
    with pytest.raises(ValueError):
        FRIRobot(q_min=[-4.0] * 7)  # wider than the hardware
    with pytest.raises(ValueError):
        SimKukaController(send_period_ms=3)
    with pytest.raises(ValueError):
        SimKukaController(client_host="10.0.0.1")
    robot = FRIRobot()
    with pytest.raises(ValueError):
        robot.command((math.nan, 0.0, 0.0))
    with pytest.raises(DeviceError, match="not open"):
        robot.position()
