"""FRI 1.15: the wire encoding, and the real driver (`devices.fri.FRIRobot`) end to end over
UDP on loopback against the simulated KUKA controller (`sim_backends.standins.fri`), which
sends from its own address (127.0.0.2) and the FRI port as Sunrise does.

Timing: the assertions are about what was sent and received (recorded by the stand-in or by
the test's own client), never about wall-clock deadlines; waits poll a condition with a
generous timeout. The stand-in judges the connection quality from the client's timing: the
tests that are not about timing give it a deadline far beyond any machine's scheduling
hiccups (`TOLERANT_S`); the tests about timing make the client late by much more than the
deadline.

Ports: every test takes free ones (`fri_port()`: free on both loopback addresses), so the
tests run next to each other and next to `ammt standins` on FRI's default port.
"""

from __future__ import annotations

import contextlib
import math
import queue
import socket
import struct
import threading
import time
import types

import numpy as np
import pytest
from readings import settled_number

import devices.fri.driver as fri_driver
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
from devices.interfaces import DeviceError, NewSample
from sim_backends.standins.fri import CONTROLLER_LOOPBACK, LOOPBACK, SimKukaController

S = SessionState
Q = ConnectionQuality
KIN = IiwaKinematics("iiwa14")
CONTROLLER = CONTROLLER_LOOPBACK
TOLERANT_S = 0.25
"""The stand-in's answer deadline in the tests that are not about timing."""


def fri_port() -> int:
    """A UDP port free on the client's and the controller's loopback address."""
    while True:
        with (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a,
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b,
        ):
            a.bind((LOOPBACK, 0))
            port = a.getsockname()[1]
            try:
                b.bind((CONTROLLER, port))
            except OSError:
                continue
            return port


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
    port = fri_port()
    kw = {"deadline_s": TOLERANT_S, **(sim_kw or {})}
    sim = SimKukaController(client_port=port, send_period_ms=period_ms, **kw)
    robot = FRIRobot(controller_host=CONTROLLER, port=port, **robot_kw)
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


def active(**kw) -> dict:
    """Stand-in options: fixed in COMMANDING_ACTIVE from the start."""
    return {"initial_state": S.COMMANDING_ACTIVE, **kw}


def monitoring(
    seq: int,
    state: SessionState = S.MONITORING_READY,
    quality: ConnectionQuality = Q.EXCELLENT,
    q=HOME,
) -> MonitoringMessage:
    commanding = state in (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)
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
        ipo_joint_position=tuple(q) if commanding else None,
        client_command_mode=ClientCommandMode.POSITION if commanding else None,
        overlay_type=1 if commanding else None,
    )


def commands(answers) -> np.ndarray:
    return np.array([a.joints for a in answers if a.joints is not None])


# ------------------------------------------------------------------ the wire


def test_monitoring_round_trip():
    for st in S:
        m = monitoring(77, st, Q.GOOD)
        data = encode_monitoring(m)
        assert len(data) <= 1500
        d = decode_monitoring(data)
        assert d.end_of_message is not None  # the bytes before endOfMessageData:
        assert decode_monitoring(data[: d.end_of_message]).end_of_message is None
        d.end_of_message = m.end_of_message = None
        assert d == m


def test_command_round_trip_and_header_only():
    c = CommandMessage(Header(COMMAND_MESSAGE_ID, 5, 4), joint_position=tuple(HOME))
    d = decode_command(encode_command(c))
    assert d.header == c.header and d.joint_position == tuple(HOME)
    assert d.end_of_message is None  # the SDK's encoder never writes endOfMessageData
    h = decode_command(encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, 6, 9))))
    assert h.joint_position is None and h.header.reflected_sequence_counter == 9
    w = (1.0, -2.0, 3.0, 0.1, 0.2, 0.3)
    t = (0.5,) * 7
    full = CommandMessage(Header(COMMAND_MESSAGE_ID, 1, 2), tuple(HOME), t, w)
    d = decode_command(encode_command(full))
    assert (d.joint_position, d.joint_torque, d.wrench) == (tuple(HOME), t, w)
    with pytest.raises(FRIDecodeError, match="message identifier"):
        decode_monitoring(encode_command(c))


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return v, i


def raw_fields(buf: bytes) -> list[tuple[int, int, object]]:
    """A protobuf message as [(field number, wire type, value)], in the order on the wire:
    an int for varints, a float for 64-bit fields, bytes for length-delimited ones. Written
    here from the protobuf encoding rules, independently of devices.fri.protocol."""
    out: list[tuple[int, int, object]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        no, wt = key >> 3, key & 7
        value: object
        if wt == 0:
            value, i = _varint(buf, i)
        elif wt == 1:
            value = struct.unpack_from("<d", buf, i)[0]
            i += 8
        elif wt == 2:
            n, i = _varint(buf, i)
            value = buf[i : i + n]
            i += n
        else:
            raise AssertionError(f"wire type {wt} in a command message")
        out.append((no, wt, value))
    assert i == len(buf)
    return out


def sdk_command_bytes(seq: int, reflected: int, joints=None) -> bytes:
    """The bytes KUKA's SDK (nanopb) writes for a command message: the required header
    fields, zeros included, then commandData with the joint positions one tag per value;
    nothing else. Built by hand from the encoding rules."""

    def var(v: int) -> bytes:
        out = bytearray()
        while True:
            b, v = v & 0x7F, v >> 7
            out.append(b | (0x80 if v else 0))
            if not v:
                return bytes(out)

    def sub(no: int, body: bytes) -> bytes:
        return var(no << 3 | 2) + var(len(body)) + body

    header = var(0x08) + var(COMMAND_MESSAGE_ID) + var(0x10) + var(seq) + var(0x18) + var(reflected)
    msg = sub(1, header)
    if joints is not None:
        values = b"".join(b"\x09" + struct.pack("<d", q) for q in joints)
        msg += sub(2, sub(1, values))
    return msg


def test_the_drivers_command_bytes_are_the_sdk_encoders_field_by_field():
    """Real datagrams from the driver, one per kind of answer: exactly the fields KUKA's
    command encoder writes (header {1, 2, 3}, commandData {1 jointPosition}), in its order,
    no endOfMessageData: the bytes the SDK would send."""
    port = fri_port()
    q_ipo = HOME + 0.01
    got: list[bytes] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ctl:
        ctl.bind((CONTROLLER, port))
        robot = FRIRobot(controller_host=CONTROLLER, port=port)
        opener = threading.Thread(target=robot.open)
        opener.start()
        seq = 0
        while opener.is_alive():  # IDLE (never answered) until the driver is listening
            seq += 1
            ctl.sendto(encode_monitoring(monitoring(seq, S.IDLE)), (LOOPBACK, port))
            opener.join(0.01)
        try:
            ctl.settimeout(1.0)
            for st in (S.MONITORING_WAIT, S.COMMANDING_WAIT, S.COMMANDING_ACTIVE):
                seq += 1
                ctl.sendto(encode_monitoring(monitoring(seq, st, q=q_ipo)), (LOOPBACK, port))
                data, addr = ctl.recvfrom(2048)
                assert addr == (LOOPBACK, port)  # answered from the FRI port
                got.append(data)
        finally:
            robot.close()
    for i, (data, joints) in enumerate(zip(got, (None, q_ipo, q_ipo), strict=True)):
        top = raw_fields(data)
        assert [(no, wt) for no, wt, _ in top] == ([(1, 2)] if joints is None else [(1, 2), (2, 2)])
        header = raw_fields(top[0][2])  # type: ignore[arg-type]
        assert [(no, wt) for no, wt, _ in header] == [(1, 0), (2, 0), (3, 0)]
        # the answers are numbered from 0, as the SDK numbers them (a zero is still written)
        assert [v for _, _, v in header] == [COMMAND_MESSAGE_ID, i, seq - 2 + i]
        if joints is not None:
            cd = raw_fields(top[1][2])  # type: ignore[arg-type]
            assert [(no, wt) for no, wt, _ in cd] == [(1, 2)]  # jointPosition only
            values = raw_fields(cd[0][2])  # type: ignore[arg-type]
            assert [(no, wt) for no, wt, _ in values] == [(1, 1)] * 7  # unpacked doubles
            np.testing.assert_array_equal([v for _, _, v in values], joints)
        assert data == sdk_command_bytes(i, seq - 2 + i, joints)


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
    port = fri_port()
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ctl,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other_port,
    ):
        ctl.bind((CONTROLLER, port))
        other_port.bind((CONTROLLER, 0))  # the controller's address, not the FRI port
        robot = FRIRobot(controller_host=CONTROLLER, port=port)
        opener = threading.Thread(target=robot.open)
        opener.start()
        seq = 0
        while opener.is_alive():  # IDLE messages until the driver is listening
            seq += 1
            ctl.sendto(encode_monitoring(monitoring(seq, S.IDLE)), (LOOPBACK, port))
            opener.join(0.01)
        try:
            assert wait_until(lambda: robot.status()["packets"] >= 1)
            time.sleep(0.05)
            s0 = robot.status()

            def exchange(m, expect_answer=True, via=ctl):
                data = m if isinstance(m, bytes) else encode_monitoring(m)
                via.sendto(data, (LOOPBACK, port))
                via.settimeout(1.0 if expect_answer else 0.1)
                if not expect_answer:
                    with pytest.raises(TimeoutError):
                        via.recvfrom(2048)
                    return None
                return decode_command(via.recvfrom(2048)[0])

            exchange(monitoring(seq + 1, S.IDLE), expect_answer=False)
            for k, st in ((2, S.MONITORING_WAIT), (3, S.MONITORING_READY)):
                a = exchange(monitoring(seq + k, st))
                assert a.joint_position is None
                assert a.header.reflected_sequence_counter == seq + k
                assert robot.status()["session_state"] == st.name
                assert not robot.status()["commanding"]
            # COMMANDING_WAIT: the interpolator's position mirrored, as the SDK's default
            q_ipo = HOME + 0.002
            a = exchange(monitoring(seq + 4, S.COMMANDING_WAIT, q=q_ipo))
            assert a.joint_position == tuple(q_ipo)
            assert not robot.status()["commanding"]
            a = exchange(monitoring(seq + 5, S.COMMANDING_ACTIVE))
            assert a.joint_position == pytest.approx(tuple(HOME), abs=1e-12)
            assert robot.status()["commanding"]
            exchange(b"\x0a\x05garbage", expect_answer=False)  # malformed: not answered
            exchange(monitoring(seq + 5, S.COMMANDING_ACTIVE), expect_answer=False)  # again
            # from the controller's address but not its FRI port: not the controller
            exchange(monitoring(seq + 6, S.COMMANDING_ACTIVE), expect_answer=False, via=other_port)
            a = exchange(monitoring(seq + 10, S.COMMANDING_ACTIVE, Q.FAIR))
            assert a.joint_position is not None
            assert a.header.reflected_sequence_counter == seq + 10
            st = robot.status()
            assert not st["commanding"] and "FAIR" in st["reason_not_commanding"]
            keys = ("dropped", "stale", "rejected", "foreign", "packets", "answers")
            delta = {k: st[k] - s0[k] for k in (*keys, "header_only", "commands")}
            assert delta == {
                "dropped": 4,
                "stale": 1,
                "rejected": 1,
                "foreign": 1,
                "packets": 6,
                "answers": 5,
                "header_only": 2,
                "commands": 3,
            }
            assert robot.external_torque() == (0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7)
        finally:
            robot.close()
            robot.close()  # safe twice


# ------------------------------------------------------------------ a client as KUKA's SDK


class SdkClient:
    """A client that behaves as KUKA's SDK client application with LBRClient's defaults:
    its UDP socket is connected to the controller's address and the FRI port (so, as the
    SDK's, it sees nothing else), it answers nothing in IDLE, answers the monitoring states
    with a joint position (the measured one, or the commanded one as the 1.15 LBRClient
    writes; `monitor_with`), mirrors the ipo position in COMMANDING_WAIT and commands
    ipo + `offset(t)` in COMMANDING_ACTIVE (KUKA's joint sine overlay example feeds back on
    ipo this way; offset None: ipo itself), every receiveMultiplier-th message. It keeps
    every decoded message in `messages`."""

    def __init__(self, port: int, offset=None, monitor_with: str = "measured") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, port))
        self.sock.connect((CONTROLLER, port))
        self.sock.settimeout(0.05)
        self.offset = offset
        self.monitor_with = monitor_with
        self.messages: list[MonitoringMessage] = []
        self._stop = threading.Event()
        self._seq = 0
        self._since = 0
        self._active_steps = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> SdkClient:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def states(self) -> list[SessionState]:
        out: list[SessionState] = []
        for m in list(self.messages):
            assert m.session_state is not None
            if not out or out[-1] is not m.session_state:
                out.append(m.session_state)
        return out

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    data = self.sock.recv(2048)
                except TimeoutError:
                    continue
                except ConnectionRefusedError:
                    continue
                m = decode_monitoring(data)
                self.messages.append(m)
                st = m.session_state
                if st is S.IDLE:
                    continue
                if st in (S.MONITORING_WAIT, S.MONITORING_READY):
                    q = (
                        m.measured_joint_position
                        if self.monitor_with == "measured"
                        else m.commanded_joint_position
                    )
                elif st is S.COMMANDING_WAIT:
                    q = m.ipo_joint_position
                else:
                    assert m.ipo_joint_position is not None
                    q = m.ipo_joint_position
                    if self.offset is not None:
                        t = self._active_steps * (m.send_period_ms or 1) * 1e-3
                        q = tuple(np.array(q) + self.offset(t))
                    self._active_steps += 1
                self._since += 1
                if self._since < (m.receive_multiplier or 1):
                    continue
                self._since = 0
                h = Header(COMMAND_MESSAGE_ID, self._seq, m.header.sequence_counter)
                self._seq += 1
                self.sock.send(encode_command(CommandMessage(h, joint_position=q)))
        except BaseException as e:
            self.error = e


@contextlib.contextmanager
def sdk_pair(period_ms: int = 2, sim_kw: dict | None = None, **client_kw):
    port = fri_port()
    kw = {"deadline_s": TOLERANT_S, **(sim_kw or {})}
    with (
        SdkClient(port, **client_kw) as client,
        SimKukaController(client_port=port, send_period_ms=period_ms, **kw) as sim,
    ):
        yield sim, client
    assert sim.error is None and client.error is None, (sim.error, client.error)


def test_the_session_starts_as_a_robot_application_opens_it():
    """No IDLE prelude: MONITORING_WAIT first, then READY as the client answers, then the
    overlay (WAIT, ACTIVE); ipo only in the commanding states, the interpolator's hold
    position, not an echo of the client."""
    with sdk_pair(2) as (sim, client):
        assert wait_until(lambda: client.states()[-1:] == [S.COMMANDING_ACTIVE], timeout=10)
        assert wait_until(lambda: len(client.messages) > 200)
    walk = [S.MONITORING_WAIT, S.MONITORING_READY, S.COMMANDING_WAIT, S.COMMANDING_ACTIVE]
    assert client.states() == walk == sim.states_seen()
    assert sim.sent["IDLE"] == 0 and client.messages[0].header.sequence_counter == 1
    qualities = [m.quality for m in client.messages]
    assert qualities[0] is Q.POOR  # a fresh session: no answers yet
    first_ready = next(
        i for i, m in enumerate(client.messages) if m.session_state is S.MONITORING_READY
    )
    assert all(q is not None and q >= Q.GOOD for q in qualities[first_ready:])
    for m in client.messages:
        if m.session_state in (S.MONITORING_WAIT, S.MONITORING_READY):
            assert m.ipo_joint_position is None and m.client_command_mode is None
        else:
            assert m.ipo_joint_position == pytest.approx(tuple(HOME), abs=1e-15)
            assert m.client_command_mode is ClientCommandMode.POSITION and m.overlay_type == 1
    # the SDK-default answers (a joint position in every state) are normal, not violations
    assert sim.violations == [] and sim.ignored["monitoring"] > 50
    assert sim.ignored["commanding_wait"] >= sim.sync_answers


@pytest.mark.parametrize("monitor_with", ["measured", "commanded"])
def test_sdk_default_monitoring_answers_are_no_violation(monitor_with):
    with sdk_pair(1, {"start_overlay": False}, monitor_with=monitor_with) as (sim, client):
        assert wait_until(
            lambda: sim.state is S.MONITORING_READY and sim.ignored["monitoring"] > 150
        )
        time.sleep(0.1)
    assert sim.state is S.MONITORING_READY and sim.violations == []
    assert sim.applied == 0  # a joint position in a monitoring state moves nothing
    np.testing.assert_array_equal(sim.set_point(), HOME)


def test_a_client_feeding_back_on_ipo_holds_its_position():
    """KUKA's examples command ipo (+ an offset). The stand-in's ipo is the interpolator's
    hold position, so the robot holds (or oscillates about it) instead of drifting."""
    with sdk_pair(2) as (sim, client):
        assert wait_until(lambda: sim.applied > 300, timeout=10)
        q = sim.joints()
    np.testing.assert_allclose(q, HOME, atol=1e-12)
    np.testing.assert_array_equal(sim.ipo_position(), HOME)
    assert sim.violations == []

    amp, freq = 0.04, 1.0  # rad on A4, Hz: the joint sine overlay

    def sine(t: float) -> np.ndarray:
        return np.array([0, 0, 0, amp * math.sin(2 * math.pi * freq * t), 0, 0, 0])

    with sdk_pair(2, offset=sine) as (sim, client):
        track = []
        assert wait_until(
            lambda: track.append(sim.set_point()[3] - HOME[3]) or sim.applied > 1000, timeout=15
        )
        ipo = {m.ipo_joint_position for m in client.messages if m.ipo_joint_position}
    assert ipo == {tuple(HOME)}  # the interpolator holds; the client's offset rides on it
    dev = np.array(track)
    assert np.max(np.abs(dev)) <= amp + 1e-12  # about the hold position, no drift
    assert np.max(dev) > 0.9 * amp and np.min(dev) < -0.9 * amp
    assert sim.violations == []


def test_measured_torque_includes_gravity():
    f_env = (0.0, 0.0, 4.0)
    with sdk_pair(2, {"env_force": lambda p, v: f_env}) as (sim, client):
        assert wait_until(lambda: len(client.messages) > 20)
    m = client.messages[-1]
    assert m.measured_torque is not None and m.external_torque is not None
    q = np.array(m.measured_joint_position)
    _, _, J = KIN.fk_jacobian(q)
    np.testing.assert_allclose(m.external_torque, J[:3].T @ f_env, atol=1e-9)
    gravity = np.array(m.measured_torque) - np.array(m.external_torque)
    np.testing.assert_allclose(gravity, sim.gravity_torque(q), atol=1e-9)
    assert abs(gravity[1]) > 10.0  # A2 carries the arm: tens of Nm at the home pose
    assert abs(sim.gravity_torque(np.zeros(7))).max() < 1e-9  # upright: nothing to hold


# ------------------------------------------------------------------ the driver end to end


@pytest.mark.parametrize("period_ms", [1, 5])
def test_walks_every_session_state(period_ms):
    seen: set = set()
    with pair(period_ms) as (sim, robot):

        def snapshot():
            st = robot.status()
            seen.add((st["session_state"], st["commanding"], st["reason_not_commanding"]))
            return len(sim.answers_of(S.COMMANDING_ACTIVE)) >= 40

        assert wait_until(snapshot, timeout=10.0, step=period_ms * 1e-3)
        st = robot.status()
        assert st["send_period_ms"] == period_ms and st["dropped"] == 0
        sim.close_session()  # the application ends: IDLE, then silence
        assert wait_until(lambda: robot.status()["session_state"] == "IDLE")
        assert wait_until(lambda: sim.sent["IDLE"] == sim.idle_messages)
        time.sleep(0.05)
        assert robot.status()["reason_not_commanding"] == "session state IDLE"
    assert sim.states_seen() == [
        S.MONITORING_WAIT,
        S.MONITORING_READY,
        S.COMMANDING_WAIT,
        S.COMMANDING_ACTIVE,
        S.IDLE,
    ]
    assert sim.answers_of(S.IDLE) == []  # nothing in IDLE
    for s in (S.MONITORING_WAIT, S.MONITORING_READY):
        answers = sim.answers_of(s)
        assert answers and all(a.kind == "header" for a in answers), s
        # every message answered (but those sent before the driver was listening)
        before = answers[0].reflected - 1 if s is S.MONITORING_WAIT else 0
        assert len(answers) >= sim.sent[s.name] - before - 2
    mirrored = sim.answers_of(S.COMMANDING_WAIT)
    assert mirrored and np.all(commands(mirrored) == HOME)  # ipo mirrored back
    active_answers = sim.answers_of(S.COMMANDING_ACTIVE)
    assert all(a.kind == "command" for a in active_answers)
    reflected = [a.reflected for a in sim.answers_of()]
    assert len(set(reflected)) == len(reflected)  # one answer per message
    assert sim.violations == [] and sim.late == 0
    # what status() said in each state (sampled, so not every state need have been seen)
    assert ("COMMANDING_ACTIVE", True, None) in seen and len(seen) >= 2
    for state, on, reason in seen:
        if state == "COMMANDING_ACTIVE":
            assert (on, reason) == (True, None)
        else:
            assert (on, reason) == (False, f"session state {state}")


def test_read_position_numbers_each_measurement_and_repeats_the_number_of_a_repeat():
    """`read_position()` gives the controller's sequence counter of the message the
    position was measured in: it moves on with the stream and stands still while no message
    arrives (every one lost), which tells the slave a repeated reading from a new one."""
    with pair(1, active()) as (sim, robot):
        p, n0 = robot.read_position()
        assert p == robot.position()
        assert wait_until(lambda: robot.read_position()[1] != n0)
        sim.drop_every(1)  # every message lost on the way
        n1 = settled_number(lambda: robot.read_position()[1])
        new = NewSample()
        assert new(n1) and not new(robot.read_position()[1])
        sim.drop_every(0)
        assert wait_until(lambda: new(robot.read_position()[1]))


def test_dropped_packets_are_counted_and_lower_the_quality():
    """Messages lost on the way are answers missed, for the controller: 1 in 7 lost brings
    the quality below GOOD, the driver holds; it commands again once they arrive."""
    with pair(1, active()) as (sim, robot):
        assert wait_until(lambda: robot.status()["commanding"])
        p0 = np.array(robot.position())
        sim.drop_every(7)
        robot.command(tuple(p0 + (0.0, 0.01, 0.0)))
        assert wait_until(lambda: sim.quality < Q.GOOD)
        assert wait_until(lambda: not robot.status()["commanding"])
        assert "below GOOD" in robot.status()["reason_not_commanding"]
        sim.drop_every(0)
        assert wait_until(lambda: robot.status()["commanding"])
        st = robot.status()
        assert st["dropped"] == sim.dropped > 0
    below = [a for a in sim.answers_of(S.COMMANDING_ACTIVE) if a.quality < Q.GOOD]
    assert below and sim.violations == []


def test_quality_drop_freezes_the_command_and_resumes():
    with pair(1, active(), max_cart_speed=0.05) as (sim, robot):
        assert wait_until(lambda: robot.status()["commanding"])
        p0 = np.array(robot.position())
        target = p0 + (0.02, 0.0, -0.01)
        robot.command(tuple(target))
        assert wait_until(lambda: sim.applied > 200)
        n_fair = len([a for a in sim.answers_of() if a.quality is Q.FAIR])  # at the start
        sim.set_quality(Q.FAIR)
        assert wait_until(lambda: not robot.status()["commanding"])
        st = robot.status()
        assert st["quality"] == "FAIR"
        assert st["reason_not_commanding"] == "connection quality FAIR (below GOOD)"
        assert wait_until(
            lambda: len([a for a in sim.answers_of() if a.quality is Q.FAIR]) > n_fair + 60
        )
        sim.set_quality(None)  # judged from the timing again: the driver answers in time
        assert wait_until(
            lambda: np.linalg.norm(np.array(sim.tool_position()) - target) < 1e-4, timeout=10.0
        )
        assert robot.status()["commanding"]
    answers = sim.answers_of(S.COMMANDING_ACTIVE)
    i_good = next(i for i, a in enumerate(answers) if a.quality >= Q.GOOD)  # session start
    i_fair = next(i for i, a in enumerate(answers) if i > i_good and a.quality is Q.FAIR)
    i_back = next(i for i, a in enumerate(answers) if i > i_fair and a.quality >= Q.GOOD)
    before = commands(answers[i_good:i_fair])
    during = commands(answers[i_fair:i_back])
    after = commands(answers[i_back:])
    assert len(during) > 50
    assert np.all(during == before[-1])  # held: not one bit changed
    assert np.any(after[-1] != before[-1])  # and moving again afterwards
    assert np.any(np.diff(before, axis=0) != 0.0)  # it was moving before
    assert sim.ignored["below_good"] >= len(during) - 2 and sim.violations == []


class LateSender:
    """The driver's socket with its answers held back by `delay` seconds (a sender thread,
    so the driver keeps reading): a client whose answers come late."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self.delay = 0.0
        self._q: queue.Queue = queue.Queue()
        self._t = threading.Thread(target=self._send, daemon=True)
        self._t.start()

    def __getattr__(self, name):
        return getattr(self._sock, name)

    def sendto(self, data, addr):
        if self.delay <= 0:
            return self._sock.sendto(data, addr)
        self._q.put((time.monotonic() + self.delay, data, addr))
        return len(data)

    def _send(self) -> None:
        while True:
            due, data, addr = self._q.get()
            if data is None:
                return
            time.sleep(max(0.0, due - time.monotonic()))
            with contextlib.suppress(OSError):
                self._sock.sendto(data, addr)

    def close(self) -> None:
        self._q.put((0.0, None, None))
        self._sock.close()


@pytest.fixture
def late_driver(monkeypatch) -> list[LateSender]:
    """The drivers opened in the test answer through a `LateSender` (the list holds them)."""
    late: list[LateSender] = []

    def make_socket(*a, **kw):
        late.append(LateSender(socket.socket(*a, **kw)))
        return late[-1]

    fake = types.SimpleNamespace(**{k: getattr(socket, k) for k in dir(socket) if k.isupper()})
    fake.socket = make_socket
    fake.gethostbyname = socket.gethostbyname
    monkeypatch.setattr(fri_driver, "socket", fake)
    return late


PERIOD_MS = 5
STRICT = {"deadline_s": None}
"""The controller's rule: an answer is due within one receive period."""


def test_a_client_answering_late_loses_quality_and_never_commands_below_good(late_driver):
    """Answers held back by 4 periods are late: the quality the controller reports falls
    below GOOD while the overlay stays (a fixed COMMANDING_ACTIVE); the driver never changes
    its command in answer to a message below GOOD and the controller applies none; on time
    again, the quality recovers and commanding goes on."""
    with pair(PERIOD_MS, active(**STRICT), max_cart_speed=0.05) as (sim, robot):
        assert sim.deadline_s == PERIOD_MS * 1e-3
        assert wait_until(lambda: robot.status()["commanding"], timeout=10)
        p0 = np.array(robot.position())
        robot.command(tuple(p0 + (0.0, 0.03, 0.0)))  # moving when the answers turn late
        assert wait_until(lambda: sim.applied > 20)
        late_driver[0].delay = 4 * PERIOD_MS * 1e-3
        assert wait_until(lambda: sim.quality < Q.GOOD, timeout=10)
        assert wait_until(lambda: not robot.status()["commanding"])
        assert "below GOOD" in robot.status()["reason_not_commanding"]
        applied = sim.applied
        assert wait_until(lambda: sim.ignored["late"] > 20)
        assert sim.quality < Q.GOOD and sim.applied == applied  # nothing applied meanwhile
        late_driver[0].delay = 0.0
        assert wait_until(lambda: sim.quality >= Q.GOOD, timeout=10)
        assert wait_until(lambda: sim.applied > applied, timeout=10)
        assert robot.status()["commanding"]
    assert sim.late > 20
    prev = None
    below = 0
    for a in sim.answers_of(S.COMMANDING_ACTIVE):
        if a.quality is not None and a.quality < Q.GOOD and prev is not None:
            assert a.joints == prev, a  # held, not one bit changed
            below += 1
        prev = a.joints
    assert below > 20 and sim.violations == []


def test_late_answers_end_the_overlay_and_the_session_comes_back(late_driver):
    """A robot application's session: quality below GOOD ends the overlay (back to
    MONITORING_WAIT, the robot holding); on time again, READY, a new overlay, COMMANDING."""
    with pair(PERIOD_MS, STRICT) as (sim, robot):
        assert wait_until(lambda: robot.status()["commanding"], timeout=10)
        late_driver[0].delay = 4 * PERIOD_MS * 1e-3
        assert wait_until(lambda: sim.state is S.MONITORING_WAIT, timeout=10)
        held = sim.set_point()
        assert wait_until(lambda: robot.status()["session_state"] == "MONITORING_WAIT")
        assert not robot.status()["commanding"]
        late_driver[0].delay = 0.0
        n = len(sim.events)
        assert wait_until(
            lambda: sim.state is S.COMMANDING_ACTIVE and len(sim.events) > n, timeout=10
        )
        assert wait_until(lambda: robot.status()["commanding"], timeout=10)
        np.testing.assert_array_equal(sim.ipo_position(), held)  # the new overlay holds there
    aborted = [e for e in sim.events if "aborted" in e[3]]
    assert aborted and aborted[0][1] is S.COMMANDING_ACTIVE
    assert sim.states_seen()[-4:] == [
        S.MONITORING_WAIT,
        S.MONITORING_READY,
        S.COMMANDING_WAIT,
        S.COMMANDING_ACTIVE,
    ]
    assert sim.violations == []


@pytest.mark.parametrize("period_ms,qd_deg", [(1, None), (5, 30.0)])
def test_position_and_velocity_limits_are_never_exceeded(period_ms, qd_deg):
    lo = HOME - np.radians(8.0)
    hi = HOME + np.radians(8.0)
    qd = IIWA14.qd_max if qd_deg is None else np.full(7, math.radians(qd_deg))
    with pair(
        period_ms,
        active(),
        q_min=lo,
        q_max=hi,
        qd_max=qd,
        max_cart_speed=None,
    ) as (sim, robot):
        far = np.array(robot.position()) + (0.8, 0.6, -0.6)  # well out of reach
        robot.command(tuple(far))
        n = 250 if period_ms == 1 else 100
        assert wait_until(lambda: len(sim.answers_of(S.COMMANDING_ACTIVE)) > n, timeout=10.0)
        assert wait_until(lambda: robot.status()["velocity_limited"] > 10)
        st = robot.status()
    q = np.vstack([HOME, commands(sim.answers_of(S.COMMANDING_ACTIVE))])
    assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
    step = qd * period_ms * 1e-3
    assert np.all(np.abs(np.diff(q, axis=0)) <= step * (1 + 1e-9) + 1e-15)
    assert st["velocity_limited"] > 0  # the limits were actually in play
    assert sim.violations == []


def test_cartesian_tracking_keeps_orientation_and_reports_external_torque():
    f_env = (0.0, 0.0, 4.0)  # the object pushes the tool up with 4 N
    with pair(1, {"env_force": lambda p, v: f_env}, origin=(0.5, 0.0, 0.6)) as (sim, robot):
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
    with pair(2, active(receive_multiplier=2)) as (sim, robot):
        assert wait_until(lambda: robot.status()["commanding"])
        robot.command(tuple(np.array(robot.position()) + (0.0, 0.0, 0.05)))
        assert wait_until(lambda: sim.applied > 40)
    gaps = np.diff([a.reflected for a in sim.answers_of()])
    assert np.all(gaps == 2)  # every second message answered
    assert sim.violations == []  # steps limited over 2 periods, checked by the controller

    with pair(1, active(command_mode=ClientCommandMode.TORQUE)) as (sim, robot):
        robot.command(tuple(np.array(robot.position()) + (0.0, 0.0, 0.05)))
        # below GOOD at the start, then GOOD and still held: the mode is not POSITION
        assert wait_until(lambda: robot.status()["quality"] in ("GOOD", "EXCELLENT"))
        assert wait_until(lambda: len(sim.answers_of()) > 150)
        st = robot.status()
        assert not st["commanding"] and "TORQUE" in st["reason_not_commanding"]
    q = commands(sim.answers_of())
    assert np.all(q == HOME)


def test_close_holds_then_goes_quiet_and_frees_the_port():
    """Closing: the last command held, then silence; the controller sees the answers stop,
    its quality falls and it ends the overlay, the robot holding that command."""
    with pair(1) as (sim, robot):
        assert wait_until(lambda: robot.status()["commanding"])
        robot.command(tuple(np.array(robot.position()) + (0.0, 0.05, 0.0)))
        assert wait_until(lambda: sim.applied > 50)
        # its receive-and-answer thread is the one the servo raises to real-time priority
        (io,) = robot.io_threads()
        assert io.is_alive() and io.name == f"fri-{robot.port}"
        robot.close()
        assert robot.io_threads() == () and not io.is_alive()
        time.sleep(0.02)  # let the answers in flight arrive
        n = len(sim.answers_of())
        last = commands(sim.answers_of())[-1]
        assert wait_until(lambda: sim.quality is Q.POOR and sim.state is S.MONITORING_WAIT)
        assert len(sim.answers_of()) == n  # nothing after close
        assert robot.status()["reason_not_commanding"] == "closing"
        np.testing.assert_allclose(sim.set_point(), last)  # the robot holds the last command
        assert "aborted" in sim.events[-1][3]
        robot.close()
        again = FRIRobot(controller_host=CONTROLLER, port=robot.port, start_timeout_s=0.5)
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
    port = fri_port()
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


def test_messages_from_another_host_or_port_are_ignored():
    port = fri_port()
    with SimKukaController(client_port=port) as sim:
        # controller_host only filters: nothing is ever sent to it
        robot = FRIRobot(controller_host="127.0.0.9", port=port, start_timeout_s=0.3)
        with pytest.raises(DeviceError, match="ignored .* datagrams from senders other than"):
            robot.open()
    assert sim.answers_of() == []
    # the controller's address but another port than the FRI port: not the controller
    other = fri_port()
    with SimKukaController(client_port=port, bind_port=other) as sim:
        robot = FRIRobot(controller_host=CONTROLLER, port=port, start_timeout_s=0.3)
        with pytest.raises(DeviceError, match=f"other than {CONTROLLER}:{port}"):
            robot.open()
        # told the controller's port, the driver takes it
        with pair_on(sim, port, controller_port=other) as robot:
            assert wait_until(lambda: len(sim.answers_of()) > 5)
    assert sim.violations == []


@contextlib.contextmanager
def pair_on(sim: SimKukaController, port: int, **kw):
    robot = FRIRobot(controller_host=CONTROLLER, port=port, **kw)
    robot.open()
    try:
        yield robot
    finally:
        robot.close()


def test_bad_arguments():
    with pytest.raises(ValueError):
        FRIRobot(q_min=[-4.0] * 7)  # wider than the hardware
    with pytest.raises(ValueError, match="controller_port"):
        FRIRobot(controller_port=70000)
    with pytest.raises(ValueError):
        SimKukaController(send_period_ms=3)
    with pytest.raises(ValueError, match="loopback"):
        SimKukaController(client_host="10.0.0.1")
    with pytest.raises(ValueError, match="own"):
        SimKukaController(bind_host=LOOPBACK)  # the client's address and port
    robot = FRIRobot()
    with pytest.raises(ValueError):
        robot.command((math.nan, 0.0, 0.0))
    with pytest.raises(DeviceError, match="not open"):
        robot.position()


def test_the_stand_in_waits_between_ticks_that_cost_more_than_its_period(monkeypatch):
    """`ammt standins` runs this loop at SCHED_FIFO: ticks that take longer than the send
    period must still leave it waiting in its select now and then (resynchronised from the
    time after the tick), or it would hold its CPU. Each tick here takes 3 periods."""
    import select as select_module

    import sim_backends.standins.fri as fri_sim

    waited = []

    def counting_select(r, w, x, timeout):
        waited.append(timeout)
        return select_module.select(r, w, x, timeout)

    monkeypatch.setattr(fri_sim, "select", types.SimpleNamespace(select=counting_select))
    with SimKukaController(client_port=fri_port(), send_period_ms=1) as sim:
        slow = sim._tick

        def slow_tick(now, dt):
            slow(now, dt)
            time.sleep(0.003)

        monkeypatch.setattr(sim, "_tick", slow_tick)
        time.sleep(0.4)
        n = len(waited)
    print(f"{sim.overruns} resynchronisations, {n} waits in 0.4 s")
    # before the fix: a handful of waits at the start, then none (about 100 ticks in a row)
    assert sim.overruns >= 5 and n >= 10, (sim.overruns, n)
