"""A simulated KUKA Sunrise controller speaking FRI 1.15 on loopback, for testing the real
driver (`devices.fri.FRIRobot`) end to end over real UDP sockets.

It behaves as KUKA's FRI client SDK (version 1.15) says the controller does; where the SDK
and its documentation are silent (the numbers of the connection-quality rule, how long the
controller synchronises in COMMANDING_WAIT), the choice is this module's and says so.

Addresses. The controller sends from a fixed address and port, `bind_host`:`bind_port`
(default 127.0.0.2 and the client's port: Sunrise uses the same FRI port number on both
sides unless the application sets another), to the client at `client_host`:`client_port`,
and takes answers only from there. The SDK's UDP connection, given the controller's address,
connects its socket to that address and the FRI port, so it accepts nothing else; on
loopback the controller therefore needs an address of its own (127.0.0.2; all of 127/8 is
loopback on Linux) to use the same port number as the client.

The session, as a robot application runs it (`initial_state=None`, the default):

- The application has opened an FRI session (`FRISession`): the controller sends
  MONITORING_WAIT from the first message (no IDLE prelude: a standard client stops on IDLE).
- MONITORING_WAIT -> MONITORING_READY once the connection quality reaches GOOD, which takes
  as many answers in time as the quality rule needs (see below); back to MONITORING_WAIT
  when it falls below GOOD.
- MONITORING_READY -> COMMANDING_WAIT when the application starts a motion with the FRI
  joint overlay (`start_overlay`, at once; a PositionHold at the commanded joints, so the
  interpolator's position `ipoData.jointPosition` holds there).
- COMMANDING_WAIT -> COMMANDING_ACTIVE after `sync_answers` answers in time to
  COMMANDING_WAIT messages (the SDK's default client mirrors the ipo position there; a
  header-only answer counts too).
- In COMMANDING_WAIT or COMMANDING_ACTIVE, quality below GOOD ends the overlay motion
  (`abort_below_good`): back to MONITORING_WAIT, the robot holding its commanded joints,
  and with `start_overlay` the application starts the overlay again once READY.
- `close_session()`: IDLE for `idle_messages` messages, then silence; `open_session()`
  opens a new session (MONITORING_WAIT, the quality judged afresh).

`initial_state=<state>` (or `set_state()`) fixes the state instead (fault injection); the
quality is still judged, commands are applied only while it is GOOD or better, and nothing
changes the state by itself.

Connection quality follows the client's timing. The controller expects an answer every
receive period (`receive_multiplier` x send period); an answer that arrives more than
`deadline_s` (default: one receive period) after the message it reflects is late. Over the
last `quality_window` messages the share of expected answers that did not come in time
(late, missing, or their message lost) gives the quality: at most 2 % EXCELLENT, at most
10 % GOOD, at most 30 % FAIR, else POOR (`QUALITY_RULE`; KUKA publishes the four levels and
that GOOD is the least fit for command mode, not its thresholds: these are this module's).
Messages before a session's start count as missed, so a session starts POOR and rises as the
client answers. `set_quality()` overrides the judged quality (fault injection).

What the controller does with answers:

- IDLE messages need none (an answer to one is recorded as a protocol violation);
- a joint position answering a monitoring or COMMANDING_WAIT message is normal (KUKA's SDK
  writes the commanded or ipo position there by default) and not applied;
- in COMMANDING_ACTIVE a joint position in time, with quality GOOD or better, becomes the set
  point after the checks a controller makes (7 finite joints, within the joint limits, a
  step from the last applied command within the velocity limits over the messages between
  the two); a command that fails one is recorded in `violations` and ignored, the robot
  holds. Late commands and commands below GOOD are ignored and counted, not violations.

The robot: a first-order lag (`lag_s`, 30 ms like the iiwa's position controller in Sec. V
of the paper) of the joints towards the set point; the arm is stiff, contact forces do not
move it. Each message carries the measured joints, the commanded joints (the set point),
the measured torque (the gravity torque of a point-mass model of the links, `LINK_MASSES_KG`,
plus the external torque), the external torque tau = J_v^T f of the contact force
`env_force(p, v)` at the tool, and, in the commanding states only, ipoData (the
interpolator's position, the client command mode and the JOINT overlay type). The SDK's
`getIpoJointPosition()` throws in the monitoring states, where ipoData has no joint position.

`tool_position()` / `tool_velocity()` expose the simulated tool so a force-sensor stand-in
can measure the same contact the torques reflect.
"""

from __future__ import annotations

import ipaddress
import math
import select
import socket
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from bridge.wire.units import SLAVE_LAG_S
from devices.fri.kinematics import HOME, IiwaKinematics, get_model
from devices.fri.protocol import (
    MAX_DATAGRAM,
    MONITORING_MESSAGE_ID,
    ClientCommandMode,
    CommandMessage,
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
"""Where the client (the driver) listens by default."""
CONTROLLER_LOOPBACK = "127.0.0.2"
"""The stand-in controller's own loopback address by default."""
FRI_PORT = 30200
"""FRI's default port, on both sides of the channel."""
OVERLAY_JOINT = 1
"""EOverlayType JOINT."""

QUALITY_RULE: tuple[tuple[float, ConnectionQuality], ...] = (
    (0.02, ConnectionQuality.EXCELLENT),
    (0.10, ConnectionQuality.GOOD),
    (0.30, ConnectionQuality.FAIR),
)
"""(largest share of expected answers missed or late, quality); above the last: POOR. This
module's own numbers (KUKA does not publish the controller's)."""

LINK_MASSES_KG = {
    "iiwa14": (4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3),
    "iiwa7": (3.45, 3.48, 4.06, 3.48, 2.16, 2.35, 3.13),
}
"""Masses of links 1-7 as the public iiwa URDFs give them (e.g. the iiwa_stack and
lbr_description packages), each placed at the middle of its segment between two joint
frames: an approximate gravity model, enough for a measured torque that is not the external
one."""
GRAVITY = 9.81
_MONITORING = (SessionState.MONITORING_WAIT, SessionState.MONITORING_READY)
_COMMANDING = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)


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
    """Quality that message reported."""
    joints: tuple[float, ...] | None
    """The commanded joints; None for a header-only answer."""
    latency: float = 0.0
    """Seconds from sending the message it answers to receiving this answer."""
    late: bool = False
    """Arrived after the deadline."""

    @property
    def kind(self) -> str:
        return "header" if self.joints is None else "command"


def _loopback(host: str, what: str) -> str:
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{what} {host!r}: the simulated controller only talks on loopback")
    return host


class SimKukaController:
    """The controller side of FRI on loopback with iiwa joint dynamics and fault injection.

    Args:
        client_host, client_port: where the FRI client (the driver) listens.
        send_period_ms: 1, 2, 5 or 10.
        model, tool: the arm and tool point (flange frame), as in `devices.fri.kinematics`.
        q0: start joints (rad), default `devices.fri.kinematics.HOME`.
        lag_s: time constant of the joints' first-order lag.
        bind_host, bind_port: the controller's own address and FRI port, the source of every
            message (default 127.0.0.2 and `client_port`; port 0 picks a free one, which no
            SDK client would accept).
        receive_multiplier: the client answers every n-th message.
        command_mode: the client command mode the overlay reports in ipoData.
        env_force: `f(p, v) -> Vec3`, the force the environment applies to the tool (N).
        initial_state: None runs the session as a robot application does (see the module
            docstring); a state fixes it there until `set_state()`.
        quality: None judges the quality from the client's timing; a value forces it.
        deadline_s: an answer later than this after its message is late (default: one
            receive period).
        quality_window: messages over which the quality is judged.
        sync_answers: answers in time in COMMANDING_WAIT before COMMANDING_ACTIVE.
        start_overlay: the application starts the overlay motion whenever the session is
            MONITORING_READY.
        abort_below_good: quality below GOOD ends the overlay (automatic sessions only).
        session_open: the session is open from the start (else `open_session()` opens it;
            until then nothing is sent).
        idle_messages: IDLE messages sent after `close_session()` before going silent.
        keep_answers: how many answers `answers` keeps (the oldest are dropped).
    """

    def __init__(
        self,
        client_host: str = LOOPBACK,
        client_port: int = FRI_PORT,
        send_period_ms: int = 1,
        *,
        model: str = "iiwa14",
        tool: Sequence[float] = (0.0, 0.0, 0.0),
        q0: Sequence[float] | None = None,
        lag_s: float = SLAVE_LAG_S,
        bind_host: str = CONTROLLER_LOOPBACK,
        bind_port: int | None = None,
        receive_multiplier: int = 1,
        command_mode: ClientCommandMode = ClientCommandMode.POSITION,
        env_force: Callable[[Vec3, Vec3], Vec3] | None = None,
        initial_state: SessionState | None = None,
        quality: ConnectionQuality | None = None,
        deadline_s: float | None = None,
        quality_window: int = 100,
        sync_answers: int = 10,
        start_overlay: bool = True,
        abort_below_good: bool = True,
        session_open: bool = True,
        idle_messages: int = 10,
        keep_answers: int = 200_000,
    ) -> None:
        if send_period_ms not in SEND_PERIODS_MS:
            raise ValueError(
                f"send_period_ms must be one of {SEND_PERIODS_MS}, got {send_period_ms}"
            )
        if receive_multiplier < 1:
            raise ValueError("receive_multiplier must be >= 1")
        if quality_window < 1 or sync_answers < 0 or idle_messages < 0:
            raise ValueError("quality_window >= 1, sync_answers >= 0, idle_messages >= 0")
        port = int(client_port)
        cport = port if bind_port is None else int(bind_port)
        if not 0 < port < 65536 or not 0 <= cport < 65536:
            raise ValueError(f"ports out of range: client {port}, controller {cport}")
        self.client = (_loopback(client_host, "client_host"), port)
        self.bind = (_loopback(bind_host, "bind_host"), cport)
        if self.bind == self.client:
            raise ValueError(
                f"the controller cannot use the client's address {client_host}:{port}: give it "
                f"its own (bind_host {CONTROLLER_LOOPBACK}) or another bind_port"
            )
        self.send_period_ms = int(send_period_ms)
        self.period = send_period_ms * 1e-3
        self.receive_multiplier = int(receive_multiplier)
        self.deadline_s = (
            self.period * self.receive_multiplier if deadline_s is None else float(deadline_s)
        )
        if not self.deadline_s > 0:
            raise ValueError("deadline_s must be > 0")
        self.model = get_model(model)
        self.kin = IiwaKinematics(self.model, tool)
        self.lag_s = float(lag_s)
        self.command_mode = command_mode
        self.env_force = env_force
        self.quality_window = int(quality_window)
        self.sync_answers = int(sync_answers)
        self.start_overlay = bool(start_overlay)
        self.abort_below_good = bool(abort_below_good)
        self.idle_messages = int(idle_messages)
        self._masses = np.array(LINK_MASSES_KG[self.model.name])

        self._lock = threading.Lock()
        self._auto = initial_state is None
        self._open = bool(session_open) or not self._auto
        self._state = (
            SessionState.MONITORING_WAIT if initial_state is None else SessionState(initial_state)
        )
        self._forced = None if quality is None else ConnectionQuality(quality)
        self._quality = ConnectionQuality.POOR
        self._idle_left = 0
        self._drop_every = 0
        q = np.array(HOME if q0 is None else q0, dtype=float)
        if q.shape != (7,) or not self.kin.within_limits(q):
            raise ValueError("q0 must be 7 joints within the model's limits")
        self._q = q.copy()
        self._qd = np.zeros(7)
        self._q_set = q.copy()
        self._q_ipo: np.ndarray | None = (
            q.copy() if self._state in _COMMANDING else None
        )  # the interpolator's position: defined only while an overlay motion runs
        self._last_applied: int | None = None  # reflected counter of the last applied command
        self._wait_answers = 0
        p, _ = self.kin.fk(q)
        self._p = p
        self._v = np.zeros(3)
        self._f = np.zeros(3)
        self._tau = np.zeros(7)
        self._tau_msr = self.gravity_torque(q)
        self._seq = 0
        self._sent_info: dict[int, tuple[SessionState, ConnectionQuality, float]] = {}
        self._pending: deque[tuple[int, float]] = deque()
        self._timely: set[int] = set()
        self._window: deque[bool] = deque()
        self._window_ok = 0
        self.answers: deque[Answer] = deque(maxlen=int(keep_answers))
        """The datagrams received from the client, in order (the newest `keep_answers`)."""
        self.violations: list[str] = []
        """Answers that broke a limit or the protocol (the robot ignored them); the first
        1000 (`violation_count` counts all)."""
        self.violation_count = 0
        self.events: list[tuple[int, SessionState, SessionState, str]] = []
        """Session state changes: (sequence counter of the first message in the new state,
        old state, new state, why)."""
        self.sent: dict[str, int] = defaultdict(int)
        """Monitoring messages sent, per session state name."""
        self.dropped = 0
        """Monitoring messages skipped by `drop_every` (lost on the way, as far as the
        client can tell)."""
        self.late = 0
        """Answers that arrived after the deadline."""
        self.ignored: dict[str, int] = defaultdict(int)
        """Joint commands not applied, by reason: "monitoring" and "commanding_wait" (normal
        SDK answers), "late", "below_good", "state_changed"."""
        self.applied = 0
        """Joint commands that became the set point."""
        self.received = 0
        """Answers received from the client (all of them; `answers` keeps the newest)."""
        self.undecodable = 0
        self.foreign = 0
        self.overruns = 0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ life cycle

    @property
    def port(self) -> int:
        """The controller's own (source) port."""
        return self.bind[1]

    def start(self) -> SimKukaController:
        if self._thread is not None:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.bind)
        except OSError as e:
            sock.close()
            raise OSError(
                f"the FRI stand-in cannot bind UDP {self.bind[0]}:{self.bind[1]}: {e.strerror or e}"
            ) from None
        sock.setblocking(False)
        self.bind = (self.bind[0], sock.getsockname()[1])
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="fri-sim", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread (it waits at most 2 ms at a time) and release the socket."""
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

    # ------------------------------------------------------------------ the application

    def open_session(self) -> None:
        """The application opens a new FRI session: MONITORING_WAIT, quality judged afresh."""
        with self._lock:
            self._open, self._auto = True, True
            self._window.clear()
            self._window_ok = 0
            self._pending.clear()
            self._timely.clear()
            self._change(SessionState.MONITORING_WAIT, "session opened")

    def close_session(self) -> None:
        """The application closes the session: IDLE for `idle_messages` messages, then
        nothing."""
        with self._lock:
            self._auto = True
            self._idle_left = self.idle_messages
            self._change(SessionState.IDLE, "session closed")
            self._end_overlay()

    # ------------------------------------------------------------------ fault injection

    def set_state(self, state: SessionState) -> None:
        """Force a session state; the automatic progression stops."""
        with self._lock:
            self._auto = False
            self._open = True
            state = SessionState(state)
            if state in _COMMANDING and self._q_ipo is None:
                self._q_ipo = self._q_set.copy()
            if state not in _COMMANDING:
                self._end_overlay()
            self._change(state, "set_state")

    def set_quality(self, quality: ConnectionQuality | None) -> None:
        """Report this quality whatever the client's timing (None: judge it again)."""
        with self._lock:
            self._forced = None if quality is None else ConnectionQuality(quality)

    def drop_every(self, n: int) -> None:
        """Lose every n-th monitoring message (0: send all)."""
        with self._lock:
            self._drop_every = max(0, int(n))

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> SessionState:
        with self._lock:
            return self._state

    @property
    def quality(self) -> ConnectionQuality:
        """The quality the last message reported."""
        with self._lock:
            return self._quality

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
        """The joint set point the simulated robot tracks (the commanded joints)."""
        with self._lock:
            return self._q_set.copy()

    def ipo_position(self) -> np.ndarray | None:
        """The interpolator's joint position (None outside the commanding states)."""
        with self._lock:
            return None if self._q_ipo is None else self._q_ipo.copy()

    def external_torque(self) -> np.ndarray:
        with self._lock:
            return self._tau.copy()

    def measured_torque(self) -> np.ndarray:
        with self._lock:
            return self._tau_msr.copy()

    def gravity_torque(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """The joint torques (Nm) that hold the links against gravity at joints q (rad): link
        i (mass `LINK_MASSES_KG`) at the middle of the segment between joint frames i-1 and
        i, the flange ending the last one."""
        axes, origins, _R, _tip = self.kin._frames(np.asarray(q, dtype=float))
        o = np.array(origins)  # o_0 .. o_6: the joint axes' origins
        z = np.array(axes)
        flange = o[6] + self.model.d[6] * z[6]
        ends = np.vstack([o[1:], flange])
        c = 0.5 * (o + ends)  # link i's point mass, i = 1..7
        w = self._masses * GRAVITY  # N, acting along -z
        tau = np.zeros(7)
        for j in range(7):
            r = c[j:] - o[j]
            # holding torque about axis z_j against the weights of links j+1..7:
            # sum_i (z_j x r_i) . (0, 0, w_i)
            tau[j] = float(np.sum((z[j, 0] * r[:, 1] - z[j, 1] * r[:, 0]) * w[j:]))
        return tau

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

    def states_seen(self) -> list[SessionState]:
        """The session states in the order they were entered (the first included)."""
        with self._lock:
            ev = list(self.events)
        first = ev[0][1] if ev else self.state
        return [first, *(e[2] for e in ev)]

    # ------------------------------------------------------------------ the loop

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        try:
            last = time.monotonic()
            deadline = last
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= deadline:
                    self._tick(now, min(now - last, 0.05))
                    last = now
                    deadline += self.period
                    # stalled, or ticks that cost more than a period: resynchronise from
                    # the time after the tick, no burst (at SCHED_FIFO a loop that never
                    # reaches the select below would hold its CPU)
                    after = time.monotonic()
                    if after - deadline > 5 * self.period:
                        self.overruns += 1
                        deadline = after + self.period
                    continue
                ready, _, _ = select.select([sock], [], [], min(deadline - now, 0.002))
                if ready:
                    self._receive()
        except BaseException as e:  # the test sees it in .error
            self.error = e

    def _violation(self, text: str) -> None:
        self.violation_count += 1
        if len(self.violations) < 1000:
            self.violations.append(text)

    def _receive(self) -> None:
        sock = self._sock
        assert sock is not None
        while True:
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM + 512)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                return
            now = time.monotonic()
            if addr != self.client:
                self.foreign += 1
                continue
            try:
                c = decode_command(data)
            except FRIDecodeError as e:
                self.undecodable += 1
                self._violation(f"undecodable answer: {e}")
                continue
            with self._lock:
                self._on_answer(now, c.header.sequence_counter, c)

    def _on_answer(self, now: float, seq: int, c: CommandMessage) -> None:
        """One decoded answer (under the lock)."""
        r = c.header.reflected_sequence_counter
        self.received += 1
        info = self._sent_info.get(r)
        if info is None:
            self.answers.append(Answer(now, seq, r, None, None, c.joint_position))
            self._violation(f"answer reflects unknown sequence counter {r}")
            return
        state, quality, t_sent = info
        latency = now - t_sent
        late = latency > self.deadline_s
        a = Answer(now, seq, r, state, quality, c.joint_position, latency, late)
        self.answers.append(a)
        if late:
            self.late += 1
        else:
            self._timely.add(r)
            if state is SessionState.COMMANDING_WAIT and self._state is state:
                self._wait_answers += 1
        if state is SessionState.IDLE:
            self._violation(f"answer {seq} to an IDLE message ({r})")
            return
        if a.joints is not None:
            self._accept(a)

    def _accept(self, a: Answer) -> None:
        if a.state in _MONITORING:
            self.ignored["monitoring"] += 1  # the SDK's default monitor(): normal
            return
        if a.state is SessionState.COMMANDING_WAIT:
            self.ignored["commanding_wait"] += 1  # the SDK's default waitForCommand()
            return
        assert a.joints is not None
        q = np.array(a.joints, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            self._violation(f"command {a.seq}: not 7 finite joints")
            return
        if self._state is not SessionState.COMMANDING_ACTIVE:
            self.ignored["state_changed"] += 1  # the overlay has ended meanwhile
            return
        if a.late:
            self.ignored["late"] += 1
            return
        if self._quality < ConnectionQuality.GOOD or (
            a.quality is not None and a.quality < ConnectionQuality.GOOD
        ):
            self.ignored["below_good"] += 1
            return
        if not self.kin.within_limits(q, 1e-12):
            self._violation(f"command {a.seq}: outside the joint limits")
            return
        n = 1 if self._last_applied is None else max(1, (a.reflected - self._last_applied))
        step = self.model.qd_max * self.period * n
        if np.any(np.abs(q - self._q_set) > step * (1.0 + 1e-9) + 1e-12):
            self._violation(
                f"command {a.seq}: joint step beyond the velocity limit "
                f"({np.max(np.abs(q - self._q_set) / step):.3f} x over {n} messages)"
            )
            return
        self._q_set = q
        self._last_applied = a.reflected
        self.applied += 1

    # ------------------------------------------------------------------ session and quality

    def _change(self, state: SessionState, why: str) -> None:
        if state is not self._state:
            self.events.append((self._seq + 1, self._state, state, why))
            self._state = state
        if state is SessionState.COMMANDING_WAIT:
            self._wait_answers = 0

    def _end_overlay(self) -> None:
        self._q_ipo = None
        self._last_applied = None

    def _judge_quality(self, now: float) -> ConnectionQuality:
        """Move the messages whose deadline has passed into the window; the quality of the
        window (under the lock)."""
        w = self.quality_window
        while self._pending and self._pending[0][1] + self.deadline_s < now:
            seq, _t = self._pending.popleft()
            ok = seq in self._timely
            self._timely.discard(seq)
            self._window.append(ok)
            self._window_ok += ok
            if len(self._window) > w:
                self._window_ok -= self._window.popleft()
        if self._forced is not None:
            return self._forced
        missed = 1.0 - min(1.0, self._window_ok * self.receive_multiplier / w)
        for worst, quality in QUALITY_RULE:
            if missed <= worst + 1e-12:
                return quality
        return ConnectionQuality.POOR

    def _advance(self) -> None:
        """One step of the application's session (under the lock)."""
        if not self._auto:
            return
        good = self._quality >= ConnectionQuality.GOOD
        st = self._state
        if st is SessionState.MONITORING_WAIT and good:
            self._change(SessionState.MONITORING_READY, "quality GOOD or better")
        elif st is SessionState.MONITORING_READY:
            if not good:
                self._change(SessionState.MONITORING_WAIT, f"quality {self._quality.name}")
            elif self.start_overlay:
                self._q_ipo = self._q_set.copy()  # PositionHold at the commanded joints
                self._last_applied = None
                self._change(SessionState.COMMANDING_WAIT, "overlay motion started")
        elif st in _COMMANDING and not good and self.abort_below_good:
            self._end_overlay()
            self._change(
                SessionState.MONITORING_WAIT, f"overlay aborted: quality {self._quality.name}"
            )
        elif st is SessionState.COMMANDING_WAIT and self._wait_answers >= self.sync_answers:
            self._change(SessionState.COMMANDING_ACTIVE, "client synchronised")

    # ------------------------------------------------------------------ one send period

    def _tick(self, now: float, dt: float) -> None:
        self._receive()
        with self._lock:
            self._quality = self._judge_quality(now)
            self._advance()
            if self._auto and self._state is SessionState.IDLE and self._idle_left <= 0:
                self._open = False  # the session's IDLE messages are out: silence
            q_set = self._q_set
            q_ipo = self._q_ipo
            state, quality, drop = self._state, self._quality, self._drop_every
            sending = self._open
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
        tau_msr = self.gravity_torque(q) + tau
        with self._lock:
            self._q, self._qd, self._p, self._v, self._f = q, qd, p, v, f
            self._tau, self._tau_msr = tau, tau_msr
        if not sending:
            return
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            seq = self._seq
            self._sent_info[seq] = (state, quality, now)
            self._sent_info.pop((seq - 5000) & 0xFFFFFFFF, None)
            if state is SessionState.IDLE:
                self._idle_left -= 1
            else:
                self._pending.append((seq, now))  # an answer is due
        if drop and seq % drop == 0:
            self.dropped += 1
            return
        t_ns = time.time_ns()
        commanding = state in _COMMANDING
        msg = MonitoringMessage(
            Header(MONITORING_MESSAGE_ID, seq, 0),
            session_state=state,
            quality=quality,
            send_period_ms=self.send_period_ms,
            receive_multiplier=self.receive_multiplier,
            number_of_joints=7,
            measured_joint_position=tuple(float(x) for x in q),
            measured_torque=tuple(float(x) for x in tau_msr),
            commanded_joint_position=tuple(float(x) for x in q_set),
            commanded_torque=(0.0,) * 7,
            external_torque=tuple(float(x) for x in tau),
            timestamp=(t_ns // 1_000_000_000, t_ns % 1_000_000_000),
            ipo_joint_position=(
                tuple(float(x) for x in q_ipo) if commanding and q_ipo is not None else None
            ),
            client_command_mode=self.command_mode if commanding else None,
            overlay_type=OVERLAY_JOINT if commanding else None,
        )
        sock = self._sock
        assert sock is not None
        try:
            sock.sendto(encode_monitoring(msg), self.client)
        except OSError:
            pass  # nobody listening yet (ICMP refused): like a controller, keep sending
        self.sent[state.name] += 1
