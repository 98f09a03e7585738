"""A simulated KUKA Sunrise controller speaking FRI 1.15 on 127.0.0.1, for testing the real
driver (`devices.fri.FRIRobot`) end to end over real UDP sockets.

Every send period (1, 2, 5 or 10 ms) its own thread:

1. reads the client's answers that arrived since the last period, records them (which
   monitoring message each one reflects, and that message's session state and quality) and,
   in COMMANDING_ACTIVE, takes a joint-position command as the new set point after checking
   it as the real controller would (7 finite joints, within the joint limits, a step from the
   previous set point within the velocity limits; a violating command is recorded in
   `violations` and ignored, the robot holds);
2. walks the session states (IDLE -> MONITORING_WAIT -> MONITORING_READY -> COMMANDING_WAIT
   -> COMMANDING_ACTIVE after the `dwell_s` times, or stays where `set_state()` put it);
3. advances the joints: a first-order lag (`lag_s`, 30 ms like the iiwa's position
   controller in Sec. V of the paper) towards the set point; the arm is stiff, contact
   forces do not move it (a position-controlled industrial arm);
4. computes the tool pose with the same forward kinematics as the driver, the contact force
   `env_force(p, v)` at the tool, and the external joint torque tau = J_v^T f;
5. sends the monitoring message to (client_host, client_port), unless `drop_every(n)` says to
   skip this one (the sequence counter still advances, so the client sees the gap).

`tool_position()` / `tool_velocity()` expose the simulated tool so a force-sensor stand-in
can measure the same contact the torques reflect. Quality is whatever `set_quality()` last
set (EXCELLENT by default): this stand-in does not degrade it from late answers, so tests do
not depend on the machine's timing.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from bridge.wire.units import SLAVE_LAG_S
from devices.fri.kinematics import HOME, IiwaKinematics, get_model
from devices.fri.protocol import (
    MAX_DATAGRAM,
    MONITORING_MESSAGE_ID,
    ClientCommandMode,
    ConnectionQuality,
    FRIDecodeError,
    Header,
    MonitoringMessage,
    SessionState,
    decode_command,
    encode_monitoring,
)
from devices.interfaces import Vec3

SEND_PERIODS_MS = (1, 2, 5, 10)
LOOPBACK = "127.0.0.1"
_STATES = list(SessionState)


@dataclass(frozen=True)
class Answer:
    """One datagram the client sent, as received."""

    t: float
    """time.monotonic() at reception."""
    seq: int
    """The client's sequence counter."""
    reflected: int
    """The controller sequence counter it answers."""
    state: SessionState | None
    """Session state of the monitoring message it answers (None: no such message)."""
    quality: ConnectionQuality | None
    joints: tuple[float, ...] | None
    """The commanded joints; None for a header-only answer."""

    @property
    def kind(self) -> str:
        return "header" if self.joints is None else "command"


class SimKukaController:
    """The controller side of FRI on 127.0.0.1 with iiwa joint dynamics and fault injection.

    Args:
        client_host, client_port: where the FRI client (the driver) listens.
        send_period_ms: 1, 2, 5 or 10.
        model, tool: the arm and tool point (flange frame), as in `devices.fri.kinematics`.
        q0: start joints (rad), default `devices.fri.kinematics.HOME`.
        lag_s: time constant of the joints' first-order lag.
        dwell_s: seconds spent in IDLE, MONITORING_WAIT, MONITORING_READY and COMMANDING_WAIT
            before moving on to COMMANDING_ACTIVE; None stays in `initial_state` until
            `set_state()`.
        initial_state: the first session state.
        quality: the connection quality reported.
        receive_multiplier: the client answers every n-th message.
        command_mode: the client command mode reported in ipoData.
        env_force: `f(p, v) -> Vec3`, the force the environment applies to the tool (N).
        bind_host, bind_port: the controller's own socket (port 0: any free one).
    """

    def __init__(
        self,
        client_host: str = LOOPBACK,
        client_port: int = 30200,
        send_period_ms: int = 1,
        *,
        model: str = "iiwa14",
        tool: Sequence[float] = (0.0, 0.0, 0.0),
        q0: Sequence[float] | None = None,
        lag_s: float = SLAVE_LAG_S,
        dwell_s: Sequence[float] | None = (0.05, 0.05, 0.05, 0.05),
        initial_state: SessionState = SessionState.IDLE,
        quality: ConnectionQuality = ConnectionQuality.EXCELLENT,
        receive_multiplier: int = 1,
        command_mode: ClientCommandMode = ClientCommandMode.POSITION,
        env_force: Callable[[Vec3, Vec3], Vec3] | None = None,
        bind_host: str = LOOPBACK,
        bind_port: int = 0,
    ) -> None:
        if send_period_ms not in SEND_PERIODS_MS:
            raise ValueError(
                f"send_period_ms must be one of {SEND_PERIODS_MS}, got {send_period_ms}"
            )
        if client_host != LOOPBACK or bind_host != LOOPBACK:
            raise ValueError("the simulated controller only talks on 127.0.0.1")
        if dwell_s is not None and len(dwell_s) != 4:
            raise ValueError(
                "dwell_s: four durations (IDLE, MONITORING_WAIT, "
                "MONITORING_READY, COMMANDING_WAIT) or None"
            )
        if receive_multiplier < 1:
            raise ValueError("receive_multiplier must be >= 1")
        self.client = (client_host, int(client_port))
        self.send_period_ms = int(send_period_ms)
        self.period = send_period_ms * 1e-3
        self.model = get_model(model)
        self.kin = IiwaKinematics(self.model, tool)
        self.lag_s = float(lag_s)
        self.dwell_s = None if dwell_s is None else tuple(float(x) for x in dwell_s)
        self.receive_multiplier = int(receive_multiplier)
        self.command_mode = command_mode
        self.env_force = env_force
        self.bind = (bind_host, int(bind_port))

        self._lock = threading.Lock()
        self._state = SessionState(initial_state)
        self._state_since = 0.0
        self._auto = dwell_s is not None
        self._quality = ConnectionQuality(quality)
        self._drop_every = 0
        q = np.array(HOME if q0 is None else q0, dtype=float)
        if q.shape != (7,) or not self.kin.within_limits(q):
            raise ValueError("q0 must be 7 joints within the model's limits")
        self._q = q.copy()
        self._qd = np.zeros(7)
        self._q_set = q.copy()
        p, _ = self.kin.fk(q)
        self._p = p
        self._v = np.zeros(3)
        self._f = np.zeros(3)
        self._tau = np.zeros(7)
        self._seq = 0
        self._sent_info: dict[int, tuple[SessionState, ConnectionQuality]] = {}
        self.answers: list[Answer] = []
        """Every datagram received from the client, in order."""
        self.violations: list[str] = []
        """Commands that broke a limit or the protocol (the robot ignored them)."""
        self.sent: dict[str, int] = defaultdict(int)
        """Monitoring messages sent, per session state name."""
        self.dropped = 0
        """Monitoring messages skipped by `drop_every`."""
        self.undecodable = 0
        self.foreign = 0
        self.overruns = 0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ life cycle

    def start(self) -> SimKukaController:
        if self._thread is not None:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(self.bind)
        sock.setblocking(False)
        self._sock = sock
        self._stop.clear()
        self._state_since = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="fri-sim", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread (it sleeps at most 2 ms at a time) and release the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> SimKukaController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ fault injection

    def set_state(self, state: SessionState) -> None:
        """Force a session state; the automatic walk stops."""
        with self._lock:
            self._state = SessionState(state)
            self._state_since = time.monotonic()
            self._auto = False

    def set_quality(self, quality: ConnectionQuality) -> None:
        with self._lock:
            self._quality = ConnectionQuality(quality)

    def drop_every(self, n: int) -> None:
        """Skip sending every n-th monitoring message (0: send all)."""
        with self._lock:
            self._drop_every = max(0, int(n))

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> SessionState:
        with self._lock:
            return self._state

    def tool_position(self) -> Vec3:
        with self._lock:
            p = self._p
        return (float(p[0]), float(p[1]), float(p[2]))

    def tool_velocity(self) -> Vec3:
        with self._lock:
            v = self._v
        return (float(v[0]), float(v[1]), float(v[2]))

    def joints(self) -> np.ndarray:
        with self._lock:
            return self._q.copy()

    def set_point(self) -> np.ndarray:
        """The joint set point the simulated robot tracks (last accepted command)."""
        with self._lock:
            return self._q_set.copy()

    def external_torque(self) -> np.ndarray:
        with self._lock:
            return self._tau.copy()

    def answers_of(
        self, state: SessionState | None = None, kind: str | None = None
    ) -> list[Answer]:
        """The recorded answers to messages of a session state, of a kind ("command",
        "header")."""
        with self._lock:
            out = list(self.answers)
        return [
            a
            for a in out
            if (state is None or a.state is state) and (kind is None or a.kind == kind)
        ]

    def counts(self) -> dict[tuple[str, str], int]:
        """{(state name, kind): answers}."""
        out: dict[tuple[str, str], int] = defaultdict(int)
        for a in self.answers_of():
            out[(a.state.name if a.state is not None else "unknown", a.kind)] += 1
        return dict(out)

    # ------------------------------------------------------------------ the loop

    def _run(self) -> None:
        try:
            last = time.monotonic()
            deadline = last
            while not self._stop.is_set():
                now = time.monotonic()
                if now < deadline:
                    time.sleep(min(deadline - now, 0.002))
                    continue
                self._tick(now, min(now - last, 0.05))
                last = now
                deadline += self.period
                if now - deadline > 5 * self.period:  # stalled: resynchronise, no burst
                    self.overruns += 1
                    deadline = now + self.period
        except BaseException as e:  # the test sees it in .error
            self.error = e

    def _receive(self, now: float) -> None:
        sock = self._sock
        assert sock is not None
        while True:
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM + 512)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                return
            if addr != self.client:
                self.foreign += 1
                continue
            try:
                c = decode_command(data)
            except FRIDecodeError as e:
                self.undecodable += 1
                self.violations.append(f"undecodable answer: {e}")
                continue
            info = self._sent_info.get(c.header.reflected_sequence_counter)
            state, quality = info if info is not None else (None, None)
            a = Answer(
                now,
                c.header.sequence_counter,
                c.header.reflected_sequence_counter,
                state,
                quality,
                c.joint_position,
            )
            with self._lock:
                self.answers.append(a)
            if info is None:
                self.violations.append(f"answer reflects unknown sequence counter {a.reflected}")
            if a.joints is not None:
                self._accept(a)

    def _accept(self, a: Answer) -> None:
        if a.state is not SessionState.COMMANDING_ACTIVE:
            self.violations.append(f"joint command answering a {a.state} message")
            return
        if self._state is not SessionState.COMMANDING_ACTIVE:
            return  # late command after the state changed: ignored, as the robot would
        q = np.array(a.joints)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            self.violations.append(f"command {a.seq}: not 7 finite joints")
            return
        if not self.kin.within_limits(q, 1e-12):
            self.violations.append(f"command {a.seq}: outside the joint limits")
            return
        step = self.model.qd_max * self.period * self.receive_multiplier
        if np.any(np.abs(q - self._q_set) > step * (1.0 + 1e-9) + 1e-12):
            self.violations.append(
                f"command {a.seq}: joint step beyond the velocity limit "
                f"({np.max(np.abs(q - self._q_set) / step):.3f} x)"
            )
            return
        with self._lock:
            self._q_set = q

    def _advance_state(self, now: float) -> None:
        with self._lock:
            if not self._auto or self._state is SessionState.COMMANDING_ACTIVE:
                return
            assert self.dwell_s is not None
            if now - self._state_since >= self.dwell_s[int(self._state)]:
                self._state = _STATES[int(self._state) + 1]
                self._state_since = now

    def _tick(self, now: float, dt: float) -> None:
        self._receive(now)
        self._advance_state(now)
        with self._lock:
            q_set = self._q_set
            state, quality, drop = self._state, self._quality, self._drop_every
        a = 1.0 - math.exp(-dt / self.lag_s) if dt > 0 else 0.0
        q_prev = self._q
        q = q_prev + (q_set - q_prev) * a
        qd = (q - q_prev) / dt if dt > 0 else np.zeros(7)
        p, _R, J = self.kin.fk_jacobian(q)
        v = J[:3] @ qd
        f = np.zeros(3)
        if self.env_force is not None:
            f = np.array(
                self.env_force(
                    (float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2]))
                ),
                dtype=float,
            )
        tau = J[:3].T @ f
        with self._lock:
            self._q, self._qd, self._p, self._v, self._f, self._tau = q, qd, p, v, f, tau
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        seq = self._seq
        self._sent_info[seq] = (state, quality)
        self._sent_info.pop((seq - 5000) & 0xFFFFFFFF, None)
        if drop and seq % drop == 0:
            self.dropped += 1
            return
        t_ns = time.time_ns()
        jp = tuple(float(x) for x in q)
        msg = MonitoringMessage(
            Header(MONITORING_MESSAGE_ID, seq, 0),
            session_state=state,
            quality=quality,
            send_period_ms=self.send_period_ms,
            receive_multiplier=self.receive_multiplier,
            number_of_joints=7,
            measured_joint_position=jp,
            measured_torque=tuple(float(x) for x in tau),
            commanded_joint_position=tuple(float(x) for x in q_set),
            commanded_torque=(0.0,) * 7,
            external_torque=tuple(float(x) for x in tau),
            timestamp=(t_ns // 1_000_000_000, t_ns % 1_000_000_000),
            ipo_joint_position=tuple(float(x) for x in q_set),
            client_command_mode=self.command_mode,
            overlay_type=1,
        )
        sock = self._sock
        assert sock is not None
        try:
            sock.sendto(encode_monitoring(msg), self.client)
        except OSError:
            pass  # nobody listening yet (ICMP refused): like a controller, keep sending
        self.sent[state.name] += 1
