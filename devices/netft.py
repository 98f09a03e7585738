"""ATI Net F/T over RDT (Raw Data Transfer): UDP port 49152, big-endian.

The wire format, written from the protocol facts (no vendor code):

- request, 8 bytes: uint16 header 0x1234, uint16 command, uint32 sample count (0 = endless);
- record, 36 bytes: uint32 rdt_sequence, uint32 ft_sequence, uint32 status, then int32 Fx, Fy,
  Fz, Tx, Ty, Tz in counts (divide by the calibration's counts per force / per torque).

`NetFTSensor` drains the socket on a daemon thread, not in `poll()`: the sensor streams faster
than the slave loop runs (1 kHz against 450 Hz), and a loop that only read in `poll()` would
let the kernel's receive buffer overflow during any hiccup, which shows up as false sequence
gaps and a burst of stale samples to drain. With the thread, `read()` is one attribute load
plus a clock check, and the stale-data timeout is measured against the time the newest sample
arrived, so a stalled stream is reported even if the loop keeps polling.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import struct
import threading
import time
from collections import deque
from typing import NamedTuple

from devices.interfaces import DeviceError, ForceSensor, Vec3

log = logging.getLogger(__name__)

RDT_PORT = 49152
RDT_HEADER = 0x1234
CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_SET_SOFTWARE_BIAS = 0x0042

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
REQUEST_SIZE = REQUEST.size  # 8
RECORD_SIZE = RECORD.size  # 36

_U32 = 0xFFFFFFFF
_LATE_WINDOW = 1024  # a record at most this far behind the newest is a late one, not a restart
_RECV_TIMEOUT_S = 0.05  # how long the receive thread blocks before checking for close()
_RESEND_S = 0.25  # the start request is repeated this often while open() waits (UDP may drop)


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


def _local_bind_host(family: int, ip: str) -> str:
    """Loopback sensors (the stand-in) are reached from loopback only; a real sensor from
    whatever interface the route picks (connect() narrows the wildcard to that one)."""
    if ipaddress.ip_address(ip.split("%", 1)[0]).is_loopback:
        return "::1" if family == socket.AF_INET6 else "127.0.0.1"
    return ""


class NetFTSensor(ForceSensor):
    """An ATI Net F/T streaming RDT to this host; force in N, torque in N·m, bias removed.

    `counts_per_force` / `counts_per_torque` come from the sensor's active calibration (its
    web page or calibration file; 1e6 is a common Net F/T default). `timeout_s` is the
    stale-data limit: once no sample has arrived for that long, `read()` raises DeviceError
    so the slave stops safely. `connect_timeout_s` bounds how long `open()` waits for the
    first sample. `bias_on_open` tares once the first sample is in, as the simulated sensor
    driver does (the slave never calls `bias()` itself, and an untared F/T reads offsets).

    `bias()` is a software tare in the driver, applied to force and torque: it is immediate
    and does not depend on a UDP request arriving. `send_device_bias()` sends RDT command
    0x42 instead, so the sensor tares its own output (and other clients see it too).

    Counters (also in `stats()`): `samples`, `gaps` (jumps in rdt_sequence), `missed`
    (sequence numbers skipped in total), `late` (duplicate or out-of-order records, dropped),
    `status_errors` (records with a non-zero status word; `last_status` keeps the last one),
    `bad_packets` (datagrams that are not a whole number of records).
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
        self.host = host
        self.port = port
        self.counts_per_force = float(counts_per_force)
        self.counts_per_torque = float(counts_per_torque)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.bias_on_open = bias_on_open
        self.local_address: tuple | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._buf = bytearray(RECORD_SIZE * 64)  # buffered mode packs several records
        self._timeout_ns = int(self.timeout_s * 1e9)
        self._reset_state()

    def _reset_state(self) -> None:
        # (t_ns received, fx, fy, fz in N, tx, ty, tz in N·m): one tuple, so a reader on
        # another thread never sees half of an update.
        self._latest: tuple[int, float, float, float, float, float, float] | None = None
        self._tare: tuple[float, float, float, float, float, float] = (0.0,) * 6
        self._last_seq: int | None = None
        self._error: BaseException | None = None
        self._arrivals: deque[int] = deque(maxlen=1000)
        self._warned_gap = False
        self._warned_status = False
        self.samples = 0
        self.gaps = 0
        self.missed = 0
        self.late = 0
        self.restarts = 0
        self.status_errors = 0
        self.last_status = 0
        self.bad_packets = 0

    @property
    def where(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    # ------------------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Start the stream and wait for its first sample; DeviceError (one line) if the
        sensor cannot be reached or does not answer within `connect_timeout_s`."""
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
        if self.bias_on_open:
            self.bias()

    def _await_first(self, sock: socket.socket) -> None:
        start = pack_request(CMD_START_REALTIME, 0)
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
        """Account for one datagram of `n` bytes in `self._buf` (one or more records)."""
        if n == 0 or n % RECORD_SIZE:
            self.bad_packets += 1
            return
        cf, ct = self.counts_per_force, self.counts_per_torque
        for off in range(0, n, RECORD_SIZE):
            seq, _ft_seq, status, fx, fy, fz, tx, ty, tz = RECORD.unpack_from(self._buf, off)
            last = self._last_seq
            if last is not None:
                d = (seq - last) & _U32
                if d == 0 or (d & 0x80000000 and (-d) & _U32 <= _LATE_WINDOW):
                    self.late += 1  # duplicate or reordered: older than what we have
                    continue
                if d & 0x80000000:
                    self.restarts += 1  # far behind: the sensor restarted its numbering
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
            self._last_seq = seq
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
            self._latest = (t_ns, fx / cf, fy / cf, fz / cf, tx / ct, ty / ct, tz / ct)
            self.samples += 1
            self._arrivals.append(t_ns)

    def _fresh(self) -> tuple[int, float, float, float, float, float, float]:
        s = self._latest
        if s is None:
            raise DeviceError(f"Net F/T at {self.where} is not open")
        age = time.monotonic_ns() - s[0]
        if age > self._timeout_ns:
            if self._error is not None:
                raise DeviceError(f"Net F/T at {self.where}: receive failed: {self._error}")
            raise DeviceError(f"Net F/T stream stalled: no sample for {age / 1e6:.0f} ms")
        return s

    # ------------------------------------------------------------------------- interface

    def poll(self, t_ns: int) -> None:
        """Nothing to service (the receive thread does the I/O); reports a dead receiver."""
        if self._error is not None and self._sock is not None:
            raise DeviceError(f"Net F/T at {self.where}: receive failed: {self._error}")

    def read(self) -> Vec3:
        """Newest force (N) minus the tare; DeviceError if the stream is stale."""
        s, z = self._fresh(), self._tare
        return (s[1] - z[0], s[2] - z[1], s[3] - z[2])

    def torque(self) -> Vec3:
        """Newest torque (N·m) minus the tare; DeviceError if the stream is stale."""
        s, z = self._fresh(), self._tare
        return (s[4] - z[3], s[5] - z[4], s[6] - z[5])

    def wrench(self) -> tuple[float, float, float, float, float, float]:
        """Force and torque of the same sample (read() then torque() may straddle two)."""
        s, z = self._fresh(), self._tare
        return (s[1] - z[0], s[2] - z[1], s[3] - z[2], s[4] - z[3], s[5] - z[4], s[6] - z[5])

    def bias(self) -> None:
        """Software tare: the newest sample (force and torque) becomes zero."""
        s = self._fresh()
        self._tare = (s[1], s[2], s[3], s[4], s[5], s[6])

    def send_device_bias(self) -> None:
        """Ask the sensor to tare itself (RDT command 0x42) and drop the software tare; the
        few samples already on their way still carry the old offset."""
        sock = self._sock
        if sock is None:
            raise DeviceError(f"Net F/T at {self.where} is not open")
        try:
            sock.send(pack_request(CMD_SET_SOFTWARE_BIAS, 0))
        except OSError as e:
            raise DeviceError(f"Net F/T at {self.where}: bias request failed: {e}") from None
        self._tare = (0.0,) * 6

    def stats(self) -> dict:
        """Counters and the measured sample rate over the last (up to) 1000 arrivals."""
        a = self._arrivals
        k = len(a)
        span = a[-1] - a[0] if k >= 2 else 0
        s = self._latest
        return {
            "samples": self.samples,
            "gaps": self.gaps,
            "missed": self.missed,
            "late": self.late,
            "restarts": self.restarts,
            "status_errors": self.status_errors,
            "last_status": self.last_status,
            "bad_packets": self.bad_packets,
            "rate_hz": (k - 1) * 1e9 / span if span > 0 else 0.0,
            "age_ms": (time.monotonic_ns() - s[0]) / 1e6 if s is not None else None,
        }
