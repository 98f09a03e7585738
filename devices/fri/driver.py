"""KUKA LBR iiwa over FRI 1.15 (pure Python): the bridge's Cartesian `Robot` on a
joint-position FRI overlay.

FRI is a client/server exchange driven by the controller: the KUKA controller sends a
monitoring message every send period (1, 2, 5 or 10 ms) to the client, which must answer each
one (or every `receiveMultiplier`-th) within that period or the connection quality drops and
the controller ends the overlay. The slave service's loop runs at about 450 Hz in Python and
cannot be relied on for that, so this driver answers from its own receive thread and the
service only exchanges the latest Cartesian target and measurements with it (`command()`,
`position()`, `velocity()`).

What the thread answers (FRI's rules):

- IDLE: nothing (as the SDK's client application).
- MONITORING_WAIT, MONITORING_READY: a header-only command message that reflects the
  controller's sequence counter (KUKA's SDK client writes a joint position here by default;
  the controller applies none outside the commanding states, so both are correct).
- COMMANDING_WAIT: the controller's interpolated joint position (ipoData.jointPosition)
  mirrored back, as the SDK's default `waitForCommand()` does (header-only when the message
  carries none).
- COMMANDING_ACTIVE: a joint-position command. On entering the state the command is anchored
  to the controller's interpolated joint position (ipoData.jointPosition, else the commanded or
  measured one) and the orientation to keep is taken there. Each period the driver moves a
  Cartesian set point towards the latest target by at most `max_cart_speed * dt`, solves the
  IK for it from the last commanded joints (`devices.fri.kinematics`, no restarts: no jumps
  between configurations), and passes the result through the command guard
  (`devices.fri.guard.CommandGuard`): clamped into the joint position limits, the joint step
  scaled so that no joint moves faster than its velocity limit over the answer period, a
  non-finite result replaced by the last command. Nothing beyond a limit is ever sent.
- COMMANDING_ACTIVE but not fit to command (connection quality below GOOD, a client command
  mode other than POSITION, anchored outside the configured limits, or closing): the driver
  keeps answering with the last commanded joints, unchanged. It does not fall silent or send
  header-only, because in COMMANDING_ACTIVE the controller expects a command every answer and
  missing ones degrade the connection further; the robot holds still instead.
  `status()["reason_not_commanding"]` says why; commanding resumes (from the held joints) when
  the reason goes away.

Who may talk to it: like the SDK's UDP connection, which connects its socket to the
controller's address and the FRI port, the driver takes datagrams only from
`controller_host`:`controller_port` (the controller's FRI port; by default the same number as
`port`, FRI's own default) and answers there; anything else is counted as `foreign`.

Frames: `position()`, `velocity()` and `command()` are in the robot's base frame shifted by
`origin` (the point of the base frame that is the bridge's world origin), with the tool point
`tool` given in the flange frame. The FRI 1.x controller sends no Cartesian data; everything
Cartesian here is the driver's own forward kinematics.

Safety notes for hardware: the default limits are the data-sheet values of the model (see
`devices.fri.kinematics`); check them against your robot and set tighter ones (and a lower
`max_cart_speed`) for first runs. The KUKA safety configuration stays in charge: if this
process dies, the controller sees the answers stop and ends the overlay itself.
"""

from __future__ import annotations

import errno
import math
import socket
import threading
import time
from collections.abc import Sequence

import numpy as np

from devices.fri.guard import CommandGuard, JointLimits
from devices.fri.kinematics import IiwaKinematics, get_model
from devices.fri.protocol import (
    COMMAND_MESSAGE_ID,
    MAX_DATAGRAM,
    ClientCommandMode,
    CommandMessage,
    ConnectionQuality,
    FRIDecodeError,
    Header,
    MonitoringMessage,
    SessionState,
    decode_monitoring,
    encode_command,
)
from devices.interfaces import DeviceError, Robot, Vec3

DEFAULT_PORT = 30200
_ANSWERING = (
    SessionState.MONITORING_WAIT,
    SessionState.MONITORING_READY,
    SessionState.COMMANDING_WAIT,
)


def _vec(x: Sequence[float], n: int, what: str) -> np.ndarray:
    a = np.array(x, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be {n} finite numbers, got {x!r}")
    return a


class FRIRobot(Robot):
    """A KUKA LBR iiwa as a Cartesian position-controlled robot over FRI 1.15.

    Args:
        controller_host: the KUKA controller's address; datagrams from other senders are
            ignored (and counted as `foreign`).
        bind_host, port: where the driver listens (FRI's client port is 30200).
        controller_port: the UDP port the controller sends from (its FRI port); None: the
            same as `port`, which is what Sunrise uses unless the robot application sets a
            different port on the controller side.
        model: "iiwa14" (R820) or "iiwa7" (R800).
        tool: tool point in the flange frame (m); the flange itself is (0, 0, 0), d7 = 0.126 m
            is part of the model.
        start_timeout_s: how long `open()` waits for the first controller message.
        q_min, q_max: joint position limits (rad), default the model's.
        qd_max: joint velocity limits (rad/s), default the model's.
        origin: the point of the robot's base frame that is the bridge's world origin (m).
        max_cart_speed: Cartesian speed limit of the set point (m/s); None: joint limits only.
        silence_timeout_s: `poll()` raises DeviceError once the controller is silent this long.
        velocity_tau_s: time constant of the low-pass on the differentiated tool position.
        ik_iterations: IK iterations per answer (the rest carries over to the next period).
        ik_damping: constant LM damping of the per-period IK (smooth near singularities).

    `guard` is the `devices.fri.guard.CommandGuard` (of q_min, q_max, qd_max) that every joint
    command goes through; its clamp counts are the `velocity_limited` and `position_limited`
    counters of `status()`.
    """

    def __init__(
        self,
        controller_host: str = "127.0.0.1",
        bind_host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        controller_port: int | None = None,
        model: str = "iiwa14",
        tool: Sequence[float] = (0.0, 0.0, 0.0),
        start_timeout_s: float = 2.0,
        q_min: Sequence[float] | None = None,
        q_max: Sequence[float] | None = None,
        qd_max: Sequence[float] | None = None,
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        max_cart_speed: float | None = 0.25,
        silence_timeout_s: float = 1.0,
        velocity_tau_s: float = 0.005,
        ik_iterations: int = 2,
        ik_damping: float = 1e-6,
    ) -> None:
        m = get_model(model)
        self.controller_host = controller_host
        self.bind_host = bind_host
        self.port = int(port)
        self.controller_port = self.port if controller_port is None else int(controller_port)
        for what, n in (("port", self.port), ("controller_port", self.controller_port)):
            if not 0 < n < 65536:
                raise ValueError(f"{what} must be 1..65535, got {n}")
        self.model = m.name
        self.start_timeout_s = float(start_timeout_s)
        self.q_min = m.q_min if q_min is None else _vec(q_min, 7, "q_min")
        self.q_max = m.q_max if q_max is None else _vec(q_max, 7, "q_max")
        self.qd_max = m.qd_max if qd_max is None else _vec(qd_max, 7, "qd_max")
        # raises ValueError unless q_min <= q_max and qd_max > 0
        self.guard = CommandGuard(
            JointLimits(tuple(self.q_min), tuple(self.q_max), tuple(self.qd_max))
        )
        if np.any(self.q_min < m.q_min) or np.any(self.q_max > m.q_max):
            raise ValueError(f"joint limits wider than the {m.name}'s own")
        self.kin = IiwaKinematics(m, tool, self.q_min, self.q_max)
        self.origin = _vec(origin, 3, "origin")
        if max_cart_speed is not None and not max_cart_speed > 0:
            raise ValueError("max_cart_speed must be > 0 or None")
        self.max_cart_speed = max_cart_speed
        self.silence_timeout_s = float(silence_timeout_s)
        self.velocity_tau_s = float(velocity_tau_s)
        self.ik_iterations = int(ik_iterations)
        self.ik_damping = float(ik_damping)

        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._first = threading.Event()
        self._closing = False
        self._held_once = threading.Event()
        self._error: BaseException | None = None
        self._controller_ip = controller_host
        self._reset_state()

    def _reset_state(self) -> None:
        # written by the receive thread, read under the lock
        self._q_meas: np.ndarray | None = None
        self._p_meas: np.ndarray | None = None
        self._v_meas = np.zeros(3)
        self._tau_ext: tuple[float, ...] | None = None
        self._last_ts_ns: int | None = None
        self._last_rx = 0.0
        self._state: SessionState | None = None
        self._quality: ConnectionQuality | None = None
        self._mode: ClientCommandMode | None = None
        self._send_period_ms: int | None = None
        self._multiplier = 1
        self._commanding = False
        self._reason: str | None = "no controller message yet"
        self._last_seq: int | None = None
        self._since_answer = 0
        self._seq = 0
        self._active = False
        self._anchor_bad: str | None = None
        self._q_cmd: np.ndarray | None = None
        self._R_ref: np.ndarray | None = None
        self._target: np.ndarray | None = None
        self.counters = {
            "packets": 0,
            "dropped": 0,
            "stale": 0,
            "rejected": 0,
            "foreign": 0,
            "answers": 0,
            "commands": 0,
            "header_only": 0,
            "velocity_limited": 0,
            "position_limited": 0,
            "cart_limited": 0,
            "ik_unconverged": 0,
        }
        self._last_reject: str | None = None
        self.guard.reset_counts()  # feeds velocity_limited and position_limited

    # ------------------------------------------------------------------ life cycle

    def open(self) -> None:
        """Bind the FRI port and wait for the controller's first monitoring message."""
        if self._thread is not None:
            return
        self._reset_state()
        self._stop.clear()
        self._first.clear()
        self._held_once.clear()
        self._closing = False
        self._error = None
        where = f"{self.bind_host}:{self.port}"
        try:  # datagrams come from a numeric address; "localhost" must match it
            self._controller_ip = socket.gethostbyname(self.controller_host)
        except OSError as e:
            raise DeviceError(
                f"cannot resolve FRI controller host {self.controller_host!r}: {e}"
            ) from None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.bind_host, self.port))
        except OSError as e:
            sock.close()
            if e.errno == errno.EADDRINUSE:
                raise DeviceError(
                    f"FRI port UDP {where} is busy (another FRI client running?)"
                ) from None
            raise DeviceError(f"cannot bind FRI port UDP {where}: {e.strerror or e}") from None
        sock.settimeout(0.05)
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name=f"fri-{self.port}", daemon=True)
        self._thread.start()
        if not self._first.wait(self.start_timeout_s):
            c = self.counters
            extra = ""
            if c["foreign"]:
                extra += (
                    f"; ignored {c['foreign']} datagrams from senders other than "
                    f"{self.controller_host}:{self.controller_port}"
                )
            if c["rejected"]:
                extra += f"; rejected {c['rejected']} malformed ({self._last_reject})"
            err = self._error
            self._shutdown()
            if err is not None:
                raise DeviceError(f"FRI receive thread failed on {where}: {err}") from None
            raise DeviceError(
                f"no FRI controller message on {where} within {self.start_timeout_s:g} s{extra}"
            )

    def io_threads(self) -> tuple[threading.Thread, ...]:
        """FRI's receive-and-answer thread, while open (it blocks on its socket between
        datagrams)."""
        t = self._thread
        return () if t is None else (t,)

    def close(self) -> None:
        """Hold, let the controller receive the held command, stop the thread, release the
        port. Safe to call twice."""
        if self._thread is None:
            return
        with self._lock:
            if self._p_meas is not None:
                self._target = self._p_meas.copy()
            self._closing = True
            active = self._active
            period = (self._send_period_ms or 10) * self._multiplier * 1e-3
        if active and self._thread.is_alive():
            self._held_once.wait(min(0.2, 5.0 * period + 0.02))
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # ------------------------------------------------------------------ Robot interface

    def _need(self) -> tuple[np.ndarray, np.ndarray]:
        """The measured joints and tool position; DeviceError before the first message."""
        if self._q_meas is None or self._p_meas is None:
            raise DeviceError("FRI robot is not open (no controller message yet)")
        return self._q_meas, self._p_meas

    def position(self) -> Vec3:
        """Measured tool position (m): forward kinematics of the measured joints."""
        return self.read_position()[0]

    def read_position(self) -> tuple[Vec3, int]:
        """`position()` and the controller's sequence counter of the monitoring message it
        was measured in: the same number as at the last call when none has arrived since."""
        with self._lock:
            _, p_meas = self._need()
            p = p_meas - self.origin
            seq = self._last_seq
        assert seq is not None  # set with the first measurement
        return (float(p[0]), float(p[1]), float(p[2])), seq

    def velocity(self) -> Vec3:
        """Tool velocity (m/s): the measured position differentiated between controller
        timestamps, low-passed with `velocity_tau_s`."""
        with self._lock:
            self._need()
            v = self._v_meas
        return (float(v[0]), float(v[1]), float(v[2]))

    def command(self, x_sd: Vec3) -> None:
        """The latest Cartesian target (m); the receive thread moves towards it."""
        t = _vec(x_sd, 3, "x_sd") + self.origin
        with self._lock:
            self._target = t

    def hold(self) -> None:
        """The target becomes the measured tool position."""
        with self._lock:
            if self._p_meas is not None:
                self._target = self._p_meas.copy()

    def poll(self, t_ns: int) -> None:
        """Surface the receive thread's failures and a silent controller as DeviceError."""
        if self._thread is None:
            return
        if self._error is not None:
            raise DeviceError(f"FRI receive thread failed: {self._error}")
        age = time.monotonic() - self._last_rx
        if age > self.silence_timeout_s:
            raise DeviceError(
                f"FRI controller {self.controller_host} silent for {age:.2f} s "
                f"on {self.bind_host}:{self.port}"
            )

    # ------------------------------------------------------------------ extras

    def joint_positions(self) -> tuple[float, ...]:
        """Measured joints (rad)."""
        with self._lock:
            q_meas, _ = self._need()
            return tuple(float(x) for x in q_meas)

    def flange_pose(self) -> tuple[Vec3, tuple[Vec3, Vec3, Vec3]]:
        """The media flange's position (m) and rotation (rows; its columns are the flange's
        axes) in the robot's base frame, not shifted by `origin`: forward kinematics of the
        measured joints (`devices.interfaces.FlangePoseSource`, for a sensor on the flange).
        At the home pose the rotation is diag(-1, 1, -1): the flange's z points down."""
        with self._lock:
            q_meas, _ = self._need()
        p_tool, R = self.kin.fk(q_meas)
        p = p_tool - R @ self.kin.tool
        rows = tuple((float(r[0]), float(r[1]), float(r[2])) for r in R)
        return (float(p[0]), float(p[1]), float(p[2])), (rows[0], rows[1], rows[2])

    def commanded_joint_positions(self) -> tuple[float, ...] | None:
        """The joints last sent (rad), None before COMMANDING_ACTIVE."""
        with self._lock:
            return None if self._q_cmd is None else tuple(float(x) for x in self._q_cmd)

    def external_torque(self) -> tuple[float, ...] | None:
        """The controller's external torque estimate (Nm), if it sends one."""
        with self._lock:
            return self._tau_ext

    def status(self) -> dict:
        """What the driver sees and decides, for logs and the service's status queryable.

        Keys: session_state, quality, client_command_mode (names, None before the first
        message); commanding (joint commands are being updated) and reason_not_commanding
        (None while commanding); send_period_ms, receive_multiplier; open;
        last_message_age_s; last_reject and error (texts or None); counters: packets
        (monitoring messages accepted), dropped (controller sequence gaps), stale
        (duplicate or older messages), rejected (malformed), foreign (other senders),
        answers, commands, header_only, velocity_limited, position_limited, cart_limited
        (answers whose step a limit cut), ik_unconverged (per-period IK still converging).
        """
        with self._lock:
            out = {
                "session_state": None if self._state is None else self._state.name,
                "quality": None if self._quality is None else self._quality.name,
                "commanding": self._commanding,
                "reason_not_commanding": self._reason,
                "send_period_ms": self._send_period_ms,
                "receive_multiplier": self._multiplier,
                "client_command_mode": None if self._mode is None else self._mode.name,
                "open": self._thread is not None,
                "last_message_age_s": (time.monotonic() - self._last_rx if self._last_rx else None),
                "last_reject": self._last_reject,
                "error": None if self._error is None else str(self._error),
            }
            out.update(self.counters)
        return out

    # ------------------------------------------------------------------ receive thread

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        try:
            while not self._stop.is_set():
                try:
                    data, addr = sock.recvfrom(MAX_DATAGRAM + 512)
                except TimeoutError:
                    continue
                except OSError:
                    if self._stop.is_set():
                        break
                    raise
                if addr[0] != self._controller_ip or addr[1] != self.controller_port:
                    with self._lock:
                        self.counters["foreign"] += 1
                    continue
                try:
                    msg = decode_monitoring(data)
                    reply = self._on_monitoring(msg)
                except FRIDecodeError as e:
                    with self._lock:
                        self.counters["rejected"] += 1
                        self._last_reject = str(e)
                    continue
                if reply is not None:
                    sock.sendto(reply, addr)
                    if self._closing and self._active:
                        self._held_once.set()
        except BaseException as e:  # surfaced by poll(); the controller then times out
            self._error = e

    def _on_monitoring(self, m: MonitoringMessage) -> bytes | None:
        """Update the measurements from one monitoring message and build the answer."""
        q = m.measured_joint_position
        if q is None or len(q) != 7 or not all(math.isfinite(x) for x in q):
            raise FRIDecodeError("monitoring message without 7 finite measured joints")
        if m.session_state is None:
            raise FRIDecodeError("monitoring message without a session state")
        seq = m.header.sequence_counter
        now = time.monotonic()
        qa = np.array(q)
        p = self.kin.position(qa)
        period_ms = m.send_period_ms if m.send_period_ms else None
        mult = m.receive_multiplier if m.receive_multiplier and m.receive_multiplier > 0 else 1
        with self._lock:
            c = self.counters
            if self._last_seq is not None:
                gap = (seq - self._last_seq) & 0xFFFFFFFF
                if gap == 0 or gap >= 0x80000000:  # duplicate or older: not answered
                    c["stale"] += 1
                    return None
                c["dropped"] += gap - 1
            else:
                gap = 1
            self._last_seq = seq
            c["packets"] += 1
            # tool velocity from the measured position and the controller's clock
            ts = m.timestamp
            ts_ns = ts[0] * 1_000_000_000 + ts[1] if ts is not None else None
            if self._p_meas is not None:
                if ts_ns is not None and self._last_ts_ns is not None and ts_ns > self._last_ts_ns:
                    dt = (ts_ns - self._last_ts_ns) * 1e-9
                else:
                    dt = gap * (period_ms or 1) * 1e-3
                v = (p - self._p_meas) / dt
                tau = self.velocity_tau_s
                self._v_meas = self._v_meas + (v - self._v_meas) * (dt / (tau + dt))
            self._last_ts_ns = ts_ns
            self._q_meas, self._p_meas = qa, p
            self._tau_ext = m.external_torque
            self._last_rx = now
            self._send_period_ms, self._multiplier = period_ms, mult
            target = None if self._target is None else self._target.copy()
            closing = self._closing
        self._first.set()

        state = m.session_state
        if state is SessionState.IDLE:
            self._since_answer = 0
            self._publish(m, False, "session state IDLE", active=False)
            return None
        self._since_answer += 1
        if self._since_answer < mult:  # not this one's turn: state news only
            self._publish(m, None, None, active=self._active)
            return None
        self._since_answer = 0
        if state is not SessionState.COMMANDING_ACTIVE:
            self._publish(m, False, f"session state {state.name}", active=False)
            mirror = None
            if state is SessionState.COMMANDING_WAIT:  # the SDK's waitForCommand(): ipo back
                ipo = m.ipo_joint_position
                if ipo is not None and len(ipo) == 7 and all(math.isfinite(x) for x in ipo):
                    mirror = np.array(ipo, dtype=float)
            return self._answer(m, mirror)

        if not self._active:  # entering COMMANDING_ACTIVE: anchor where the controller is
            anchor = m.ipo_joint_position or m.commanded_joint_position or q
            if len(anchor) != 7 or not all(math.isfinite(x) for x in anchor):
                anchor = q
            qc = np.array(anchor, dtype=float)
            bad = None
            if not self.guard.within_limits(qc, 1e-9):
                worst = int(np.argmax(np.maximum(qc - self.q_max, self.q_min - qc)))
                bad = (
                    f"robot at A{worst + 1} = {math.degrees(qc[worst]):.2f} deg, outside "
                    "the configured joint limits"
                )
            _, R = self.kin.fk(qc)
            with self._lock:
                self._q_cmd, self._R_ref, self._anchor_bad = qc, R, bad
            self._active = True

        reason = None
        qual = m.quality
        if closing:
            reason = "closing"
        elif qual is None or qual < ConnectionQuality.GOOD:
            reason = (
                f"connection quality {qual.name if qual is not None else 'unknown'} (below GOOD)"
            )
        elif m.client_command_mode not in (None, ClientCommandMode.POSITION):
            reason = (
                f"client command mode {m.client_command_mode.name} (only POSITION is supported)"
            )
        elif self._anchor_bad is not None:
            reason = self._anchor_bad
        if reason is None and target is not None:
            dt = (period_ms or 1) * mult * 1e-3
            self._step(target, dt)
        self._publish(m, reason is None, reason, active=True)
        return self._answer(m, self._q_cmd)

    def _step(self, target: np.ndarray, dt: float) -> None:
        """Move the joint command one answer period towards the Cartesian target, within
        the Cartesian speed, joint position and joint velocity limits."""
        q0 = self._q_cmd
        assert q0 is not None and self._R_ref is not None
        c = self.counters
        p0 = self.kin.position(q0)
        delta = target - p0
        dist = math.sqrt(float(delta @ delta))
        if dist < 1e-12:
            return
        if self.max_cart_speed is not None and dist > self.max_cart_speed * dt:
            delta *= self.max_cart_speed * dt / dist
            c["cart_limited"] += 1
        r = self.kin.ik(
            p0 + delta,
            q0,
            self._R_ref,
            max_iter=self.ik_iterations,
            restarts=0,
            damping=self.ik_damping,
        )
        if not r.converged:
            c["ik_unconverged"] += 1
        g = self.guard
        q1 = g.apply(q0, r.q, dt)  # a non-finite r.q gives q0 back: the command holds
        with self._lock:
            self._q_cmd = q1
            c["velocity_limited"] = g.velocity_clamps
            c["position_limited"] = g.position_clamps

    def _publish(
        self, m: MonitoringMessage, on: bool | None, reason: str | None, active: bool
    ) -> None:
        """Make a message's session state and the decision taken on it visible to status()
        together, so a reader never sees a new state with the previous state's reason."""
        with self._lock:
            self._state, self._quality = m.session_state, m.quality
            self._mode = m.client_command_mode
            if on is not None:
                self._commanding = on
                self._reason = reason
            if not active:
                self._active = False

    def _answer(self, m: MonitoringMessage, q_cmd: np.ndarray | None) -> bytes:
        # the SDK numbers its answers from 0 (post-increment)
        h = Header(COMMAND_MESSAGE_ID, self._seq, m.header.sequence_counter)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        jp = None if q_cmd is None else tuple(float(x) for x in q_cmd)
        data = encode_command(CommandMessage(h, joint_position=jp))
        with self._lock:
            self.counters["answers"] += 1
            self.counters["commands" if jp is not None else "header_only"] += 1
        return data
