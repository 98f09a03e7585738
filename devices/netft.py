"""ATI Net F/T over RDT (Raw Data Transfer): UDP port 49152, big-endian.

The wire format, written from the protocol facts (no vendor code):

- request, 8 bytes: uint16 header 0x1234, uint16 command (0 stop, 2 start real-time
  streaming, 3 start buffered streaming, 0x42 software bias), uint32 sample count (0 = endless);
- record, 36 bytes: uint32 rdt_sequence, uint32 ft_sequence, uint32 status, then int32 Fx, Fy,
  Fz, Tx, Ty, Tz in counts (divide by the calibration's counts per force / per torque). A
  real-time datagram carries one record, a buffered one several (the sensor's RDT buffer size).

Sequence numbers: `rdt_sequence` starts at 1 in every output stream (every start request);
`ft_sequence` counts the sensor's internal samples (7000 per second) and never resets. So:
a record whose ft_sequence is not ahead of the newest one's (up to 1 s of samples back) is a
duplicate or was reordered on the way (*late*, dropped); one whose rdt_sequence went back (or
stood still) while its ft_sequence moved on opens a new stream (a *restart*, counted, not a
gap), as does an ft_sequence far back (the sensor itself restarted); rdt_sequence jumping
ahead is a *gap* (records lost on the way). A restart whose first records were all lost and
whose numbers happen to continue the old stream's cannot be told from a gap.

Frames and formulas. B is the robot's base frame (the bridge's world frame has the same axes,
only its origin moves), F the flange frame, S the sensor's own frame (what it reports in):

    R_BS = R_BF R_FS                      R_BF from the robot driver's kinematics
                                          (`FlangePoseSource.flange_pose()`), R_FS from
                                          `mount_rpy_deg`, the sensor's origin at
                                          `mount_offset` in F
    f_g = m R_BS^T g_B,  t_g = c x f_g    the tool's weight and its torque, in S (mass m =
                                          `tool_mass`, centre of mass c = `tool_com` in S,
                                          gravity g_B = `gravity` in B)
    b   = w_raw(0) - (f_g, t_g)(0)        the bias, taken with the tool free (no contact)
    f_S = f_raw - b_f - f_g               the contact's force and torque in S
    t_S = t_raw - b_t - t_g
    f_B = R_BS f_S,  t_B = R_BS t_S       the same in B (torque about the sensor's origin)

The sensor reports the load on its tool side, i.e. the force the environment applies to the
tool: pressing the tool down onto a table, the table pushes it up (+z in B). At the iiwa's home
pose the flange is rotated diag(-1, 1, -1) (its z points down), so with R_FS = I the sensor
reads a *negative* Fz and `read()` a positive z. With no robot pose (a fixed sensor, or a
robot driver without `flange_pose()`), R_BF = I: the sensor frame is `mount_rpy_deg` applied
to the base frame.

`NetFTSensor` drains the socket on a daemon thread, not in `poll()`: the sensor streams faster
than the slave loop runs (1 kHz and more against 450 Hz), and a loop that only read in
`poll()` would let the kernel's receive buffer overflow during any hiccup, which shows up as
false sequence gaps and a burst of stale samples to drain. With the thread, `read()` is an
attribute load, the flange pose and a few products, and the stale-data timeout is measured
against the time the newest sample arrived, so a stalled stream is reported even if the loop
keeps polling. Every accepted record is also queued, in order, for `drain()`.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

from devices.interfaces import DeviceError, FlangePoseSource, ForceSensor, Mat3, Vec3

log = logging.getLogger(__name__)

RDT_PORT = 49152
RDT_HEADER = 0x1234
CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_SET_SOFTWARE_BIAS = 0x0042
FT_RATE_HZ = 7000
"""The Net F/T's internal sample rate: ft_sequence advances 7000 per second."""
STANDARD_GRAVITY = 9.80665

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
REQUEST_SIZE = REQUEST.size  # 8
RECORD_SIZE = RECORD.size  # 36

Wrench = tuple[float, float, float, float, float, float]

_U32 = 0xFFFFFFFF
_HALF = 0x80000000
_FT_LATE_WINDOW = FT_RATE_HZ  # a record whose ft_sequence is at most 1 s of samples behind
# the newest one's is late (a duplicate or reordered on the way); further back, the sensor
# itself restarted
_RECV_TIMEOUT_S = 0.05  # how long the receive thread blocks before checking for close()
_RESEND_S = 0.25  # the start request is repeated this often while open() waits (UDP may drop)
_DATAGRAM_MAX = 65536  # a buffered datagram of any RDT buffer size fits
_IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class RdtRecord(NamedTuple):
    """One RDT record as on the wire: sequence numbers, status word, six axes in counts."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    fx: int
    fy: int
    fz: int
    tx: int
    ty: int
    tz: int


class Sample(NamedTuple):
    """One accepted record as the driver keeps it: arrival time (monotonic ns), sequence
    numbers, status, and the raw force (N) and torque (N·m) in the sensor frame (no bias,
    no compensation)."""

    t_ns: int
    rdt_sequence: int
    ft_sequence: int
    status: int
    fx: float
    fy: float
    fz: float
    tx: float
    ty: float
    tz: float


def pack_request(command: int, count: int = 0) -> bytes:
    """The 8-byte RDT request; `count` 0 asks for an endless stream."""
    return REQUEST.pack(RDT_HEADER, command, count)


def unpack_request(data: bytes) -> tuple[int, int]:
    """(command, count) of an RDT request; ValueError if it is not one (size or header)."""
    if len(data) != REQUEST_SIZE:
        raise ValueError(f"RDT request must be {REQUEST_SIZE} bytes, got {len(data)}")
    header, command, count = REQUEST.unpack(data)
    if header != RDT_HEADER:
        raise ValueError(f"RDT request header must be 0x{RDT_HEADER:04x}, got 0x{header:04x}")
    return command, count


def pack_record(rec: RdtRecord) -> bytes:
    """The 36-byte RDT record (what the sensor sends; the stand-in uses it)."""
    return RECORD.pack(*rec)


def unpack_record(data: bytes | bytearray | memoryview, offset: int = 0) -> RdtRecord:
    """The RDT record at `offset` of `data` (struct.error if fewer than 36 bytes remain)."""
    return RdtRecord(*RECORD.unpack_from(data, offset))


# ----------------------------------------------------------------------------- 3-D helpers


def rpy_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> Mat3:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees about fixed axes (URDF's `rpy`
    convention): the rotation of a frame turned first about x by roll, then about the
    original y by pitch, then about the original z by yaw."""
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


def mat_mul(a: Mat3, b: Mat3) -> Mat3:
    """a b."""
    b0, b1, b2 = b
    return (
        _row(a[0], b0, b1, b2),
        _row(a[1], b0, b1, b2),
        _row(a[2], b0, b1, b2),
    )


def _row(r: Vec3, b0: Vec3, b1: Vec3, b2: Vec3) -> Vec3:
    return (
        r[0] * b0[0] + r[1] * b1[0] + r[2] * b2[0],
        r[0] * b0[1] + r[1] * b1[1] + r[2] * b2[1],
        r[0] * b0[2] + r[1] * b1[2] + r[2] * b2[2],
    )


def mat_vec(a: Mat3, v: Sequence[float]) -> Vec3:
    """a v."""
    x, y, z = v[0], v[1], v[2]
    return (
        a[0][0] * x + a[0][1] * y + a[0][2] * z,
        a[1][0] * x + a[1][1] * y + a[1][2] * z,
        a[2][0] * x + a[2][1] * y + a[2][2] * z,
    )


def mat_t_vec(a: Mat3, v: Sequence[float]) -> Vec3:
    """a^T v."""
    x, y, z = v[0], v[1], v[2]
    return (
        a[0][0] * x + a[1][0] * y + a[2][0] * z,
        a[0][1] * x + a[1][1] * y + a[2][1] * z,
        a[0][2] * x + a[1][2] * y + a[2][2] * z,
    )


def cross(a: Sequence[float], b: Sequence[float]) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _vec3(name: str, v: Sequence[float]) -> Vec3:
    try:
        t = tuple(float(c) for c in v)
    except (TypeError, ValueError):
        raise ValueError(f"Net F/T {name} must be 3 numbers, got {v!r}") from None
    if len(t) != 3 or not all(math.isfinite(c) for c in t):
        raise ValueError(f"Net F/T {name} must be 3 finite numbers, got {v!r}")
    return (t[0], t[1], t[2])


def _as_mat3(R: Sequence[Sequence[float]]) -> Mat3:
    r0, r1, r2 = R
    return (
        (float(r0[0]), float(r0[1]), float(r0[2])),
        (float(r1[0]), float(r1[1]), float(r1[2])),
        (float(r2[0]), float(r2[1]), float(r2[2])),
    )


def _local_bind_host(family: int, ip: str) -> str:
    """Loopback sensors (the stand-in) are reached from loopback only; a real sensor from
    whatever interface the route picks (connect() narrows the wildcard to that one)."""
    if ipaddress.ip_address(ip.split("%", 1)[0]).is_loopback:
        return "::1" if family == socket.AF_INET6 else "127.0.0.1"
    return ""


class NetFTSensor(ForceSensor):
    """An ATI Net F/T streaming RDT to this host, mounted on the robot's flange: `read()` is
    the contact force in the robot's base (world) frame, bias and tool weight removed (see
    the module docstring for the frames and formulas).

    Calibration: `counts_per_force` / `counts_per_torque` come from the sensor's active
    calibration (its web page's configuration page; 1e6 is a common Net F/T value).

    Mounting: `mount_rpy_deg` (roll, pitch, yaw in degrees, `rpy_matrix`) is the sensor
    frame's rotation R_FS relative to the flange, `mount_offset` (m) the sensor origin in the
    flange frame. `robot` is the robot the sensor is mounted on (the registry passes it); if
    it is a `FlangePoseSource` its flange rotation is read at every `read()`, else (None, or
    a fixed sensor) the flange is taken as the base frame (identity).

    Tool: `tool_mass` (kg) and `tool_com` (its centre of mass in the sensor frame, m) describe
    what hangs on the sensor; its weight, `tool_mass * gravity` (`gravity` in the base frame,
    m/s^2, default straight down: set it for a robot mounted on a wall or a ceiling) turned
    into the sensor frame, is removed from every reading, and its torque about the sensor.

    `timeout_s` is the stale-data limit: once no sample has arrived for that long, `read()`
    raises DeviceError so the slave stops safely. `connect_timeout_s` bounds how long `open()`
    waits for the first sample. `bias_on_open` tares once the first `bias_samples` samples
    are in; the tool must be free then (no contact) and still: the bias is the mean of the
    newest `bias_samples` readings minus the tool's expected weight at that pose (a mean, so
    the sensor's noise does not become an offset). `buffered` asks for buffered streaming
    (RDT command 3, several records per datagram, as set by the sensor's RDT buffer size)
    instead of real-time (command 2).

    `bias()` is a software tare in the driver, applied to force and torque: it is immediate
    and does not depend on a UDP request arriving. `send_device_bias()` sends RDT command
    0x42 instead, so the sensor tares its own output (and other clients see it too).

    Counters (also in `stats()`): `samples`, `datagrams`, `gaps` (jumps in rdt_sequence),
    `missed` (sequence numbers skipped in total), `late` (duplicate or out-of-order records,
    dropped), `restarts` (a new output stream: rdt_sequence back at its start while
    ft_sequence moved on), `status_errors` (records with a non-zero status word;
    `last_status` keeps the last one), `bad_packets` (datagrams that are not a whole number
    of records), `queue_dropped` (records that fell off the `drain()` queue unread).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = RDT_PORT,
        counts_per_force: float = 1e6,
        counts_per_torque: float = 1e6,
        timeout_s: float = 0.1,
        connect_timeout_s: float = 1.0,
        bias_on_open: bool = True,
        buffered: bool = False,
        mount_rpy_deg: Sequence[float] = (0.0, 0.0, 0.0),
        mount_offset: Sequence[float] = (0.0, 0.0, 0.0),
        tool_mass: float = 0.0,
        tool_com: Sequence[float] = (0.0, 0.0, 0.0),
        gravity: Sequence[float] = (0.0, 0.0, -STANDARD_GRAVITY),
        robot: object | None = None,
        queue_size: int = 8192,
        bias_samples: int = 32,
    ) -> None:
        if not 0 < port < 65536:
            raise ValueError(f"Net F/T port must be 1..65535, got {port}")
        for name, v in (
            ("counts_per_force", counts_per_force),
            ("counts_per_torque", counts_per_torque),
            ("timeout_s", timeout_s),
            ("connect_timeout_s", connect_timeout_s),
        ):
            if not v > 0:
                raise ValueError(f"Net F/T {name} must be > 0, got {v}")
        if not (isinstance(tool_mass, int | float) and math.isfinite(tool_mass) and tool_mass >= 0):
            raise ValueError(
                f"Net F/T tool_mass must be a finite number >= 0 (kg), got {tool_mass!r}"
            )
        for name, n in (("queue_size", queue_size), ("bias_samples", bias_samples)):
            if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
                raise ValueError(f"Net F/T {name} must be an integer >= 1, got {n!r}")
        self.host = host
        self.port = port
        self.counts_per_force = float(counts_per_force)
        self.counts_per_torque = float(counts_per_torque)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.bias_on_open = bias_on_open
        self.buffered = bool(buffered)
        self.mount_rpy_deg = _vec3("mount_rpy_deg", mount_rpy_deg)
        self.mount_offset = _vec3("mount_offset", mount_offset)
        self.mount_rotation: Mat3 = rpy_matrix(*self.mount_rpy_deg)
        self.tool_mass = float(tool_mass)
        self.tool_com = _vec3("tool_com", tool_com)
        self.gravity = _vec3("gravity", gravity)
        self.robot = robot
        self._flange = robot if isinstance(robot, FlangePoseSource) else None
        self.pose_source = (
            "robot flange" if self._flange is not None else "none (fixed sensor: identity)"
        )
        self.local_address: tuple | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._buf = bytearray(_DATAGRAM_MAX)
        self._timeout_ns = int(self.timeout_s * 1e9)
        self._queue_size = queue_size
        self.bias_samples = bias_samples
        self._recent_lock = threading.Lock()
        self._reset_state()

    def _reset_state(self) -> None:
        # the newest Sample: one tuple, so a reader on another thread never sees half of one
        self._latest: Sample | None = None
        self._tare: Wrench = (0.0,) * 6
        self._last_seq: int | None = None
        self._last_ft: int | None = None
        self._error: BaseException | None = None
        self._arrivals: deque[int] = deque(maxlen=1000)
        self._queue: deque[Sample] = deque(maxlen=self._queue_size)
        self._recent: deque[Sample] = deque(maxlen=self.bias_samples)  # what bias() averages
        self._warned_gap = False
        self._warned_status = False
        self.samples = 0
        self.datagrams = 0
        self.gaps = 0
        self.missed = 0
        self.late = 0
        self.restarts = 0
        self.status_errors = 0
        self.last_status = 0
        self.bad_packets = 0
        self.queue_dropped = 0
        self.ft_step = 0

    @property
    def where(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    @property
    def tare(self) -> Wrench:
        """The software bias b (sensor frame, N and N·m): the transducer's offset."""
        return self._tare

    @property
    def start_command(self) -> int:
        return CMD_START_BUFFERED if self.buffered else CMD_START_REALTIME

    # ------------------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Start the stream and wait for its first sample (then bias, if `bias_on_open`);
        DeviceError (one line) if the sensor cannot be reached or does not answer within
        `connect_timeout_s`, or the robot's flange pose is not known."""
        if self._sock is not None:
            return
        self._reset_state()
        try:
            family, _, _, _, addr = socket.getaddrinfo(
                self.host, self.port, type=socket.SOCK_DGRAM
            )[0]
        except socket.gaierror as e:
            msg = f"cannot resolve Net F/T host {self.host!r}: {e.strerror}"
            raise DeviceError(msg) from None
        ip = addr[0]
        if not isinstance(ip, str):  # IPv4/IPv6 addresses are (host, port, ...)
            raise DeviceError(f"Net F/T host {self.host!r} resolved to a non-IP address {addr!r}")
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((_local_bind_host(family, ip), 0))
            sock.connect(addr)  # only the sensor's datagrams are delivered to this socket
            self.local_address = sock.getsockname()
            self._await_first(sock)
        except BaseException as e:
            self._send_quiet(sock, CMD_STOP)  # it may have heard us even if we never heard it
            sock.close()
            if isinstance(e, ConnectionRefusedError):
                raise DeviceError(self._unreachable()) from None
            if isinstance(e, OSError):
                raise DeviceError(
                    f"cannot reach Net F/T at {self.where}: {e.strerror or e}"
                ) from None
            raise
        sock.settimeout(_RECV_TIMEOUT_S)
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._receive, name=f"netft-{self.where}", daemon=True
        )
        self._thread.start()
        try:
            if self._flange is not None:
                self.sensor_rotation()  # DeviceError now if the robot cannot say where it is
            if self.bias_on_open:
                deadline = time.monotonic() + self.connect_timeout_s
                while len(self._recent) < self.bias_samples and time.monotonic() < deadline:
                    time.sleep(0.001)
                self.bias()
        except BaseException:
            self.close()
            raise

    def _await_first(self, sock: socket.socket) -> None:
        start = pack_request(self.start_command, 0)
        now = time.monotonic()
        deadline = now + self.connect_timeout_s
        resend = now
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise DeviceError(
                    f"no answer from Net F/T at {self.where} within {self.connect_timeout_s:g} s"
                )
            if now >= resend:
                sock.send(start)
                resend = now + _RESEND_S
            sock.settimeout(max(1e-3, min(deadline, resend) - now))
            try:
                n = sock.recv_into(self._buf)
            except TimeoutError:
                continue
            self._ingest(n, time.monotonic_ns())
            if self._latest is not None:
                return

    def _unreachable(self) -> str:
        return (
            f"no answer from Net F/T at {self.where}: port unreachable (nothing is listening there)"
        )

    def io_threads(self) -> tuple[threading.Thread, ...]:
        """Net F/T's receive thread, while open (it blocks on its socket between
        datagrams)."""
        t = self._thread
        return () if t is None else (t,)

    def close(self) -> None:
        """Stop the stream (RDT command 0) and release the socket. Safe to call twice."""
        sock, self._sock = self._sock, None
        if sock is None:
            return
        self._stop.set()
        self._send_quiet(sock, CMD_STOP)
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        sock.close()
        self._latest = None

    def restart_stream(self) -> None:
        """Send the start request again: the sensor begins a new output stream (rdt_sequence
        from 1), which the driver counts as a restart, not as a gap."""
        sock = self._sock
        if sock is None:
            raise DeviceError(f"Net F/T at {self.where} is not open")
        try:
            sock.send(pack_request(self.start_command, 0))
        except OSError as e:
            raise DeviceError(f"Net F/T at {self.where}: start request failed: {e}") from None

    @staticmethod
    def _send_quiet(sock: socket.socket, command: int) -> None:
        try:
            sock.send(pack_request(command, 0))
        except OSError:
            pass

    # ------------------------------------------------------------------------- receiving

    def _receive(self) -> None:
        sock, buf, stop = self._sock, self._buf, self._stop
        assert sock is not None
        while not stop.is_set():
            try:
                n = sock.recv_into(buf)
            except TimeoutError:
                continue
            except ConnectionRefusedError:
                continue  # the sensor went away; the stale-data timeout reports it
            except OSError as e:
                if not stop.is_set():
                    self._error = e
                return
            self._ingest(n, time.monotonic_ns())

    def _ingest(self, n: int, t_ns: int) -> None:
        """Account for one datagram of `n` bytes in `self._buf` (one or more records, in
        order)."""
        if n == 0 or n % RECORD_SIZE:
            self.bad_packets += 1
            return
        self.datagrams += 1
        cf, ct = self.counts_per_force, self.counts_per_torque
        queue = self._queue
        for off in range(0, n, RECORD_SIZE):
            seq, ft, status, fx, fy, fz, tx, ty, tz = RECORD.unpack_from(self._buf, off)
            last, last_ft = self._last_seq, self._last_ft
            if last is not None and last_ft is not None:
                d = (seq - last) & _U32
                dft = (ft - last_ft) & _U32
                ft_back = (-dft) & _U32 if dft & _HALF else 0
                if dft == 0 or 0 < ft_back <= _FT_LATE_WINDOW:
                    self.late += 1  # a duplicate or an older sample than what we have
                    continue
                if ft_back or d == 0 or d & _HALF:
                    # rdt_sequence back at the start while ft_sequence moved on: a new
                    # output stream; or ft_sequence far back: the sensor restarted
                    self.restarts += 1
                elif d > 1:
                    self.gaps += 1
                    self.missed += d - 1
                    if not self._warned_gap:
                        self._warned_gap = True
                        log.warning(
                            "Net F/T at %s: %d sample(s) missed (rdt_sequence %d "
                            "after %d); further gaps are only counted (stats())",
                            self.where,
                            d - 1,
                            seq,
                            last,
                        )
                else:
                    self.ft_step = dft  # the next record of the stream: 7000 Hz / its rate
            self._last_seq = seq
            self._last_ft = ft
            if status:
                self.status_errors += 1
                self.last_status = status
                if not self._warned_status:
                    self._warned_status = True
                    log.warning(
                        "Net F/T at %s reports status 0x%08x; further ones are only "
                        "counted (stats())",
                        self.where,
                        status,
                    )
            s = Sample(t_ns, seq, ft, status, fx / cf, fy / cf, fz / cf, tx / ct, ty / ct, tz / ct)
            if len(queue) == self._queue_size:
                self.queue_dropped += 1
            queue.append(s)
            with self._recent_lock:
                self._recent.append(s)
            self._latest = s
            self.samples += 1
            self._arrivals.append(t_ns)

    def _fresh(self) -> Sample:
        s = self._latest
        if s is None:
            raise DeviceError(f"Net F/T at {self.where} is not open")
        age = time.monotonic_ns() - s.t_ns
        if age > self._timeout_ns:
            if self._error is not None:
                raise DeviceError(f"Net F/T at {self.where}: receive failed: {self._error}")
            raise DeviceError(f"Net F/T stream stalled: no sample for {age / 1e6:.0f} ms")
        return s

    # ------------------------------------------------------------------------- frames

    def flange_rotation(self) -> Mat3:
        """R_BF: the robot's flange rotation now, identity without a robot pose."""
        if self._flange is None:
            return _IDENTITY
        return _as_mat3(self._flange.flange_pose()[1])

    def sensor_rotation(self) -> Mat3:
        """R_BS = R_BF R_FS: the sensor frame's axes (columns) in the base frame, now."""
        if self._flange is None:
            return self.mount_rotation
        return mat_mul(self.flange_rotation(), self.mount_rotation)

    def sensor_pose(self) -> tuple[Vec3, Mat3]:
        """The sensor origin (m) and R_BS in the base frame; the origin is the flange's
        position plus `mount_offset`, or `mount_offset` itself without a robot pose."""
        if self._flange is None:
            return self.mount_offset, self.mount_rotation
        p, R = self._flange.flange_pose()
        R_BF = _as_mat3(R)
        o = mat_vec(R_BF, self.mount_offset)
        return (p[0] + o[0], p[1] + o[1], p[2] + o[2]), mat_mul(R_BF, self.mount_rotation)

    def tool_load(self, R_BS: Mat3 | None = None) -> Wrench:
        """The tool's weight and its torque about the sensor origin, in the sensor frame, at
        sensor rotation R_BS (default: now)."""
        m = self.tool_mass
        if m == 0.0:
            return (0.0,) * 6
        if R_BS is None:
            R_BS = self.sensor_rotation()
        g = mat_t_vec(R_BS, self.gravity)
        f = (m * g[0], m * g[1], m * g[2])
        t = cross(self.tool_com, f)
        return (f[0], f[1], f[2], t[0], t[1], t[2])

    def frames(self, s: Sample) -> tuple[Wrench, Wrench]:
        """(sensor-frame wrench, base-frame wrench) of sample `s` (e.g. one of `drain()`),
        bias and tool load removed, at the current pose."""
        R = self.sensor_rotation()
        z, g = self._tare, self.tool_load(R)
        ws = (
            s.fx - z[0] - g[0],
            s.fy - z[1] - g[1],
            s.fz - z[2] - g[2],
            s.tx - z[3] - g[3],
            s.ty - z[4] - g[4],
            s.tz - z[5] - g[5],
        )
        fb, tb = mat_vec(R, ws[:3]), mat_vec(R, ws[3:])
        return ws, (fb[0], fb[1], fb[2], tb[0], tb[1], tb[2])

    # ------------------------------------------------------------------------- interface

    def poll(self, t_ns: int) -> None:
        """Nothing to service (the receive thread does the I/O); reports a dead receiver."""
        if self._error is not None and self._sock is not None:
            raise DeviceError(f"Net F/T at {self.where}: receive failed: {self._error}")

    def read(self) -> Vec3:
        """Newest contact force (N) in the base frame, bias and tool weight removed;
        DeviceError if the stream is stale."""
        return self.read_sample()[0]

    def read_sample(self) -> tuple[Vec3, int]:
        """`read()` and the sample's ft_sequence (the sensor's own counter, which never
        resets): the same number as at the last call when nothing has arrived since."""
        s = self._fresh()
        w = self.frames(s)[1]
        return (w[0], w[1], w[2]), s.ft_sequence

    def torque(self) -> Vec3:
        """Newest contact torque (N·m) about the sensor origin, in the base frame."""
        w = self.frames(self._fresh())[1]
        return (w[3], w[4], w[5])

    def wrench(self) -> Wrench:
        """Force and torque of the same sample in the base frame (read() then torque() may
        straddle two)."""
        return self.frames(self._fresh())[1]

    def sensor_wrench(self) -> Wrench:
        """Force and torque of the newest sample in the sensor frame, bias and tool weight
        removed."""
        return self.frames(self._fresh())[0]

    def wrenches(self) -> tuple[Wrench, Wrench]:
        """(sensor frame, base frame) of the same sample and pose."""
        return self.frames(self._fresh())

    def raw_wrench(self) -> Wrench:
        """The newest sample as the sensor sent it (sensor frame, N and N·m, no bias)."""
        s = self._fresh()
        return (s.fx, s.fy, s.fz, s.tx, s.ty, s.tz)

    def drain(self) -> list[Sample]:
        """Every record accepted since the last call, in stream order (raw, sensor frame; at
        most `queue_size`, older ones are counted in `queue_dropped`)."""
        q, out = self._queue, []
        while q:
            out.append(q.popleft())
        return out

    def bias(self) -> None:
        """Software tare with the tool free and still: the mean of the newest `bias_samples`
        readings minus the tool's weight at the current pose becomes the zero of force and
        torque."""
        self._fresh()
        with self._recent_lock:
            recent = list(self._recent)
        k = len(recent)
        mean = [sum(r[i] for r in recent) / k for i in range(4, 10)]
        g = self.tool_load()
        self._tare = (
            mean[0] - g[0],
            mean[1] - g[1],
            mean[2] - g[2],
            mean[3] - g[3],
            mean[4] - g[4],
            mean[5] - g[5],
        )

    def send_device_bias(self) -> None:
        """Ask the sensor to tare itself (RDT command 0x42; the tool must be free). Its output
        then lacks the tool's weight at this pose, which the software tare puts back so the
        compensation stays right at other poses. The few samples already on their way still
        carry the old offset."""
        sock = self._sock
        if sock is None:
            raise DeviceError(f"Net F/T at {self.where} is not open")
        g = self.tool_load()
        try:
            sock.send(pack_request(CMD_SET_SOFTWARE_BIAS, 0))
        except OSError as e:
            raise DeviceError(f"Net F/T at {self.where}: bias request failed: {e}") from None
        self._tare = (-g[0], -g[1], -g[2], -g[3], -g[4], -g[5])

    def stats(self) -> dict:
        """Counters, the measured sample rate over the last (up to) 1000 arrivals, and the
        last ft_sequence step between records (7000 Hz / the RDT output rate)."""
        a = self._arrivals
        k = len(a)
        span = a[-1] - a[0] if k >= 2 else 0
        s = self._latest
        return {
            "samples": self.samples,
            "datagrams": self.datagrams,
            "gaps": self.gaps,
            "missed": self.missed,
            "late": self.late,
            "restarts": self.restarts,
            "status_errors": self.status_errors,
            "last_status": self.last_status,
            "bad_packets": self.bad_packets,
            "queue_dropped": self.queue_dropped,
            "ft_step": self.ft_step,
            "rate_hz": (k - 1) * 1e9 / span if span > 0 else 0.0,
            "age_ms": (time.monotonic_ns() - s.t_ns) / 1e6 if s is not None else None,
            "pose": self.pose_source,
        }
