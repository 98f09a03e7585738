"""The servo process (`bridge.services.servo`): its shared-memory slots and ring, the loop
statistics, and its faults: the servo killed, the network process killed or stopped while
the servo renders a force (the force must ramp to zero, the device's forces go off, the
servo exit), a device that fails to open, a factory that cannot be pickled.

The network side here is this module's `Network` (the test process, or a subprocess that
is killed); the device is `PressingDevice`, which writes every force and enable to a file,
so what the servo did stays readable after the processes are gone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.services import servo as sv
from bridge.services import servo_proc, shm
from bridge.services.config import MasterServiceConfig, SlaveServiceConfig
from bridge.services.loop import LoopStats
from bridge.services.master_servo import master_layout
from bridge.services.slave_servo import SlaveRowExtras, slave_layout
from bridge.wire.messages import MasterToSlave, SlaveToMaster
from devices.interfaces import DeviceError, ForceSensor, HapticDevice, Robot

HERE = Path(__file__).resolve().parent
SLAVE_BOOT = 77


# ---------------------------------------------------------------- shared memory, unit


def test_seqlock_round_trip_and_a_writer_stopped_mid_write():
    buf = memoryview(bytearray(64))
    a = shm.Seqlock(buf, 0, "qd")
    assert a.read() == (0, 0.0)
    a.write(5, 2.5)
    b = shm.Seqlock(buf, 0, "qd")  # another process's view of the same bytes
    assert b.read() == (5, 2.5)
    shm._SEQ.pack_into(buf, 0, shm._SEQ.unpack_from(buf, 0)[0] + 1)  # odd: mid-write
    assert b.read() is None


def test_ring_keeps_order_across_the_wrap_and_drops_when_full():
    cap = 8
    ring = shm.RowRing(memoryview(bytearray(shm.RowRing.HEADER + cap * 64)), 0, "qd", cap, 16)
    got: list = []
    for i in range(20):
        assert ring.push((i, i * 0.5), bytes([i]) * (i % 3))
        if i % 3 == 2:
            got += ring.pop_all()
    got += ring.pop_all()
    assert [v for v, _ in got] == [(i, i * 0.5) for i in range(20)]
    assert [p for _, p in got] == [bytes([i]) * (i % 3) for i in range(20)]
    for i in range(cap):
        assert ring.push((i, 0.0))
    assert not ring.push((99, 0.0))
    assert ring.dropped == 1
    assert len(ring.pop_all()) == cap
    with pytest.raises(ValueError):
        ring.push((1, 1.0), b"x" * 17)


def test_message_slot_round_trip():
    slot = shm.MessageSlot(SlaveToMaster)
    m = SlaveToMaster(3, 123, 800.0, 2, 1, True, -0.001, 2.5, (0.1, 0.2, -0.3), 2, 9, 8, 7)
    import struct

    packed = struct.pack("<" + slot.fmt, *slot.flatten(m))
    assert slot.build(struct.unpack("<" + slot.fmt, packed)) == m


# ---------------------------------------------------------------- loop statistics


def test_loop_stats_whole_run_and_worst_second():
    period = 1_000_000
    rng = np.random.default_rng(0)
    n = 5500
    t = 10**9 + np.arange(n, dtype=np.int64) * period
    lat = rng.integers(0, 20_000, n)
    lat[2000:3000] += 100_000  # second 2 is the worst: 100 us more
    over = np.zeros(n, dtype=np.int64)
    over[4500:] = 3  # three overruns in second 4
    s = LoopStats(period)
    for i in range(0, n, 333):  # batches that cross windows
        s.add(t[i : i + 333], lat[i : i + 333], over[i : i + 333])
    out = s.summary()
    run, worst = out["run"], out["worst_second"]
    assert run["ticks"] == n and run["overruns"] == 3
    assert run["overrun_fraction"] == pytest.approx(3 / (n + 3))
    # the histogram's percentiles to its 1-us bin (rounded up)
    for q, key in ((50, "lateness_us_p50"), (99, "lateness_us_p99")):
        exact = np.percentile(lat, q) / 1e3
        assert exact - 1.0 <= run[key] <= exact + 1.0
    assert run["lateness_us_max"] == lat.max() / 1e3
    assert run["overruns_max_per_s"] == 3
    # the overruns of second 4 rank before the lateness of second 2
    assert worst["t_s"] == 4.0 and worst["ticks"] == 1000 and worst["overruns"] == 3
    assert worst["lateness_us_p99"] == pytest.approx(np.percentile(lat[4000:5000], 99) / 1e3)


def test_without_overruns_the_highest_p99_is_the_worst_second():
    period = 1_000_000
    rng = np.random.default_rng(1)
    lat = rng.integers(0, 20_000, 4000)
    lat[1000:2000] += 100_000
    s = LoopStats(period)
    s.add(10**9 + np.arange(4000, dtype=np.int64) * period, lat, np.zeros(4000))
    w = s.summary()["worst_second"]
    assert w["t_s"] == 1.0 and w["overruns"] == 0
    assert w["lateness_us_p99"] == pytest.approx(np.percentile(lat[1000:2000], 99) / 1e3)


def test_a_short_run_has_its_open_window_as_worst():
    s = LoopStats(1_000_000)
    s.add([10, 1_000_010], [5000, 7000], [0, 0])
    w = s.summary()["worst_second"]
    assert w is not None and w["ticks"] == 2


# ---------------------------------------------------------------- processes


class PressingDevice(HapticDevice):
    """A handle pressed down at 20 mm/s (so the adaptive model's force grows) that writes
    `f <normal force> <the tick's time, ns>` per tick, `enable 0/1` and `close` to
    `record`."""

    def __init__(self, record: str, fail_open: bool = False, fail_zero: bool = False) -> None:
        self.record = record
        self.fail_open = fail_open
        self.fail_zero = fail_zero
        """Refuse the zero force once a force was rendered (a device failing at the end)."""
        self.pushed = False
        self.t0: int | None = None
        self.t_ns = 0
        self.p = (0.0, 0.0, 0.0)

    def open(self) -> None:
        if self.fail_open:
            raise DeviceError("no such device: the test's")
        self.fh = open(self.record, "a", buffering=1)  # noqa: SIM115

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.write("close\n")
            self.fh.close()

    def poll(self, t_ns: int) -> None:
        self.t0 = self.t0 or t_ns
        self.t_ns = t_ns
        self.p = (0.0, 0.0, -min(0.02 * (t_ns - self.t0) * 1e-9, 0.02))

    def position(self):
        return self.p

    def velocity(self):
        return (0.0, 0.0, -0.02)

    def set_force(self, f) -> None:
        if self.fail_zero and self.pushed and f[2] == 0.0:
            raise DeviceError("the test's device refuses the zero force")
        self.pushed = self.pushed or f[2] > 0.0
        self.fh.write(f"f {f[2]:.6f} {self.t_ns}\n")

    def enable_force(self, on: bool) -> None:
        self.fh.write(f"enable {int(on)}\n")


def make_pressing(record: str, fail_open: bool = False, fail_zero: bool = False) -> PressingDevice:
    return PressingDevice(record, fail_open, fail_zero)


def config(stall_limit_s: float = 60.0, render_ms: float | None = None) -> MasterServiceConfig:
    cfg = MasterServiceConfig()
    # no SCHED_FIFO, no pinning: the test machine is shared
    cfg.master.servo_rt_priority = 0
    cfg.master.servo_cpu = -2
    cfg.watchdog.stall_limit_s = stall_limit_s
    if render_ms is not None:
        cfg.watchdog.render_ms = render_ms
    return cfg


class Network:
    """The network side of a servo without Zenoh: starts it, then offers a pressing slave's
    messages every millisecond (a contact with a stiffness estimate)."""

    def __init__(
        self,
        record: str,
        fail_open: bool = False,
        fail_zero: bool = False,
        stall_limit_s: float = 60.0,
        render_ms: float | None = None,
    ) -> None:
        import functools

        self.rows: list = []
        self.servo = sv.Servo(
            "master",
            master_layout(),
            config(stall_limit_s, render_ms),
            1234,
            functools.partial(make_pressing, record, fail_open, fail_zero),
            self.rows.extend,
        )
        self.stop = threading.Event()
        self._feeder: threading.Thread | None = None

    def start(self) -> None:
        self.servo.wait_ready(60.0)
        self.servo.go()
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._feeder.start()

    def _feed(self) -> None:
        seq = 0
        while not self.stop.is_set():
            seq += 1
            now = time.monotonic_ns()
            m = SlaveToMaster(seq, now, 800.0, 1, 1, True, 0.0, 2.0, (0, 0, -0.004), 2, SLAVE_BOOT)
            self.servo.offer(m, now)
            time.sleep(0.001)

    def f_m(self) -> float:
        v = self.servo.status()
        return 0.0 if v is None else v.f_m

    def start_pressing(self, f_min: float = 1.0, timeout_s: float = 30.0) -> None:
        """`start`, then wait until the servo renders more than `f_min` (at most
        `timeout_s`; the caller's assertions say whether it got there)."""
        self.start()
        t_end = time.monotonic() + timeout_s
        while self.f_m() < f_min and time.monotonic() < t_end:
            time.sleep(0.01)


def run_network(record: str, stall_limit_s: float = 60.0, render_ms: float | None = None) -> None:
    """A network process for the kill and stall tests (run as a subprocess): prints the
    servo's pid once it renders more than 1 N, then feeds until killed."""
    net = Network(record, stall_limit_s=stall_limit_s, render_ms=render_ms)
    net.start_pressing()
    print(f"pressing {net.servo.pid} {net.f_m():.3f}", flush=True)
    while True:
        time.sleep(1.0)


def forces(record: Path) -> tuple[list[float], list[str]]:
    lines = record.read_text().splitlines()
    return [float(x.split()[1]) for x in lines if x.startswith("f ")], lines


def force_times(record: Path) -> np.ndarray:
    """The tick time (s) of each force line, as `forces` lists them."""
    lines = record.read_text().splitlines()
    return np.array([int(x.split()[2]) * 1e-9 for x in lines if x.startswith("f ")])


def gone(pid: int) -> bool:
    """Ended (a zombie whose parent died counts: it runs no more)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@pytest.fixture
def network_proc(tmp_path):
    procs: list[subprocess.Popen] = []

    def start(
        record: Path, stall_limit_s: float = 60.0, render_ms: float | None = None
    ) -> tuple[subprocess.Popen, int]:
        code = (
            f"import sys; sys.path.insert(0, {str(HERE)!r}); from test_servo import "
            f"run_network; run_network({str(record)!r}, {stall_limit_s}, {render_ms})"
        )
        p = subprocess.Popen(
            [sys.executable, "-c", code],
            stdout=subprocess.PIPE,
            stderr=open(tmp_path / "network.log", "w"),  # noqa: SIM115
            text=True,
            cwd=tmp_path,
        )
        procs.append(p)
        line = p.stdout.readline() if p.stdout else ""
        assert line.startswith("pressing"), (line, (tmp_path / "network.log").read_text())
        return p, int(line.split()[1])

    yield start
    for p in procs:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGCONT)
            p.kill()
            p.wait(10)


def _wait_gone(pid: int, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if gone(pid):
            return True
        time.sleep(0.02)
    return False


def _assert_ramped_to_zero(record: Path, n_before: int, within_ticks: int = 1000) -> None:
    """Pressing before the fault; after it, the force rises at most until the silence is
    seen (the watchdog's 50 ms, as for a silent slave, and its render-through when the
    network process is stalled but there), then ramps down (over its 50 ms: tens of ticks
    of falling force, not a step) to zero, and the forces go off, all within
    `within_ticks` servo periods."""
    f, lines = forces(record)
    assert max(f[:n_before]) > 1.0  # it was pressing
    assert f[-1] == 0.0
    assert "enable 0" in lines and lines[-1] == "close"
    after = np.array(f[n_before:])
    peak = int(np.argmax(after))
    down = after[peak:]
    last = int(np.flatnonzero(down > 0)[-1]) + 1 if np.any(down > 0) else 0
    ramp = down[:last]
    assert np.all(np.diff(ramp) <= 1e-9)  # falling all the way
    # a ramp over the watchdog's 50 ms (a step would be one tick): by the ticks' own times,
    # since a loaded machine runs fewer ticks in it (overruns), not a shorter ramp
    t = force_times(record)[n_before:]
    assert len(ramp) >= 3 and t[peak + last] - t[peak] >= 0.04
    # the whole of it within `within_ticks` servo periods: silence seen, ramped, stopped
    assert peak + last < within_ticks


@pytest.mark.slow
def test_network_killed_the_servo_ramps_to_zero_and_exits(tmp_path, network_proc):
    record = tmp_path / "device.txt"
    proc, servo_pid = network_proc(record)
    n_before = len(forces(record)[0])
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    # watchdog timeout 50 ms + ramp 50 ms; the servo ends at once when its parent is gone
    assert _wait_gone(servo_pid, 10.0)
    _assert_ramped_to_zero(record, n_before)
    log = (tmp_path / "network.log").read_text()
    assert "servo stopped: the network process is gone; forces off" in log


def _count_lines(record: Path) -> int:
    return len(record.read_text().splitlines())


@pytest.mark.slow
def test_network_stalled_the_servo_ramps_to_zero_holds_and_resumes(tmp_path, network_proc):
    """A stalled network process (SIGSTOP) is silence: the force ramps to zero as for a
    silent slave, the servo keeps running (forces on, rendering zero) for the whole stall,
    and presses again once the network is back (SIGCONT), without a restart. Here without
    the master's render-through (`render_ms = 0`: ramp at the watchdog's timeout), so that a
    1.5 s stall shows the ramp and the hold at zero; the render-through is
    tests/services/test_hold_cuts.py's."""
    record = tmp_path / "device.txt"
    proc, servo_pid = network_proc(record, render_ms=0.0)
    n_before = len(forces(record)[0])
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        time.sleep(1.5)  # the watchdog's 50 ms, the ramp's 50 ms, then zero for > 1 s
        f_stalled, lines = forces(record)
        assert not gone(servo_pid) and "close" not in lines
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    during = np.array(f_stalled[n_before:])
    assert len(during) > 100 and during[-1] == 0.0  # still ticking, rendering zero
    peak = int(np.argmax(during))
    first_zero = peak + int(np.flatnonzero(during[peak:] == 0.0)[0])
    t = force_times(record)[n_before:]
    assert t[first_zero] - t[peak] >= 0.04  # a ramp over the watchdog's 50 ms, not a step
    assert np.all(during[first_zero:] == 0.0)  # no force while the stall lasts
    # back: the feeder offers messages again and the force comes back (ramped up)
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and max(forces(record)[0][len(f_stalled) :] or [0]) < 1.0:
        time.sleep(0.05)
    after = np.array(forces(record)[0][len(f_stalled) :])
    assert after.max() > 1.0 and not gone(servo_pid)
    # up over the resume ramp (the handle kept pressing during the stall, so the model's
    # force is far above 1 N by now: 1 N is reached within the ramp, but not in one step)
    rise = after[: int(np.argmax(after > 1.0)) + 1]
    assert len(rise[rise > 0]) >= 5
    log = (tmp_path / "network.log").read_text()
    assert "the network process is stalled" in log
    assert "the network process is back after a" in log
    assert "servo stopped" not in log


@pytest.mark.slow
def test_a_network_stall_past_the_bound_ends_the_servo_naming_it(tmp_path, network_proc):
    record = tmp_path / "device.txt"
    proc, servo_pid = network_proc(record, stall_limit_s=1.0)
    n_before = len(forces(record)[0])
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        assert _wait_gone(servo_pid, 20.0)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    # the bound (1 s) comes before the render-through's end (5 s): at the bound the force
    # ramps at once (not a step to zero when the servo ends), then the servo ends
    f = np.array(forces(record)[0][n_before:])
    _assert_ramped_to_zero(record, n_before, within_ticks=len(f) + 1)
    log = (tmp_path / "network.log").read_text()
    assert "servo stopped: the network process was stalled for" in log
    assert "longer than [watchdog] stall_limit_s = 1" in log


@pytest.mark.slow
def test_servo_killed_the_network_ends_with_an_error(tmp_path):
    record = tmp_path / "device.txt"
    net = Network(str(record))
    try:
        net.start()
        t_end = time.monotonic() + 30
        while not net.rows and time.monotonic() < t_end:
            time.sleep(0.01)
        os.kill(net.servo.pid, signal.SIGKILL)
        stop = threading.Event()
        timer = threading.Timer(20.0, stop.set)
        timer.start()
        net.servo.wait(stop)
        timer.cancel()
        assert not stop.is_set()  # it ended by itself
        assert net.servo.error is not None and "signal 9" in net.servo.error
        assert net.rows  # what came before the death was handed over
    finally:
        net.stop.set()
        net.servo.close()


@pytest.mark.slow
def test_stop_turns_the_forces_off_and_reports_finished(tmp_path):
    record = tmp_path / "device.txt"
    net = Network(str(record))
    try:
        net.start_pressing()
        net.servo.stop()
        assert net.servo.state() == sv.FINISHED
        assert net.servo.error is None
        extras = net.servo.ch.read_extras()
        assert extras["end"] == "stopped by the network process"
        assert "sched" in extras and "affinity" in extras
        # every row the servo pushed was drained: ticks are contiguous in time
        built = [(net.servo.ch.row.build(v), p) for v, p in net.rows]
        t = np.array([tk.t_ns for (tk, _), _ in built])
        assert len(t) > 10 and np.all(np.diff(t) > 0)
        sent = [ex.sent_seq for (_, ex), p in built if p]
        assert sent == list(range(1, len(sent) + 1))  # every message, in order
    finally:
        net.stop.set()
        net.servo.close()
    f, lines = forces(record)
    assert max(f) > 1.0 and f[-1] == 0.0 and lines[-2:] == ["enable 0", "close"]


def test_a_device_that_refuses_the_zero_force_still_has_its_forces_turned_off(tmp_path):
    """The end of the loop sets zero, then turns the forces off: a device that raises on
    the first still gets the second (and the device is closed)."""
    record = tmp_path / "device.txt"
    net = Network(str(record), fail_zero=True)
    try:
        net.start_pressing()
        net.servo.stop()
    finally:
        net.stop.set()
        net.servo.close()
    f, lines = forces(record)
    assert max(f) > 1.0 and lines[-2:] == ["enable 0", "close"]


@pytest.mark.slow
def test_a_device_that_fails_to_open_is_reported(tmp_path):
    net = Network(str(tmp_path / "device.txt"), fail_open=True)
    try:
        with pytest.raises(sv.ServoError, match="no such device: the test's"):
            net.servo.wait_ready(60.0)
    finally:
        net.servo.close()


def test_a_factory_that_cannot_be_pickled_says_what_can(tmp_path):
    dev = PressingDevice(str(tmp_path / "d.txt"))
    with pytest.raises(sv.ServoError, match="functools.partial"):
        sv.Servo("master", master_layout(), config(), 1, lambda: dev, list)


# ---------------------------------------------------------------- the slave's servo


class RecordingRobot(Robot):
    """A robot that goes where it is told and writes `cmd <z>`, `hold`, `close`."""

    def __init__(self, record: str) -> None:
        self.record = record
        self.p = (0.0, 0.0, 0.0)

    def open(self) -> None:
        self.fh = open(self.record, "a", buffering=1)  # noqa: SIM115

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.write("close\n")
            self.fh.close()

    def position(self):
        return self.p

    def velocity(self):
        return (0.0, 0.0, 0.0)

    def command(self, x_sd) -> None:
        self.p = tuple(x_sd)
        self.fh.write(f"cmd {x_sd[2]:.6f}\n")

    def hold(self) -> None:
        self.fh.write("hold\n")


class NoForce(ForceSensor):
    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self):
        return (0.0, 0.0, 0.0)

    def bias(self) -> None:
        pass


def make_slave_devices(record: str) -> tuple[RecordingRobot, NoForce]:
    return RecordingRobot(record), NoForce()


class HalfRateForce(NoForce):
    """A sensor streaming at half the loop's rate: every sample is read twice."""

    def __init__(self) -> None:
        self.reads = 0

    def read_sample(self):
        self.reads += 1
        return (0.0, 0.0, 0.0), self.reads // 2


def make_half_rate_devices(record: str) -> tuple[RecordingRobot, HalfRateForce]:
    return RecordingRobot(record), HalfRateForce()


def test_the_slave_ring_row_is_a_slave_tick_then_the_loop_s_figures():
    """The servo's ring row is generated from the SlaveTick and SlaveRowExtras dataclasses:
    the /slave/tick record's values in their order and types (as the log packs them), then
    the extras, and read back by name."""
    import struct

    from bridge.control.station import SlaveTick
    from bridge.logs.columns import row_struct
    from bridge.logs.session import TICKS

    tk = SlaveTick(1, (2.0, 3.0, 4.0), 5.0, 6, 7, True, (8.0, 9.0, 10.0), 11, 12.0, 13, 14.0, False)
    flat = (tk.t_ns, *tk.p_s, tk.f_e, tk.taken_seq, tk.taken_boot, tk.holding, *tk.x_sd,
            tk.mode, tk.k, tk.segment, tk.f_e_true, tk.fresh)  # fmt: skip
    from bridge.services.shm import Record

    row = Record(*slave_layout().row_classes)
    ex = SlaveRowExtras(15, 16, 17, True)
    assert row.values(tk, ex) == (*flat, 15, 16, 17, True)
    tick_fmt = row.fmt[: -len(Record(SlaveRowExtras).fmt)]
    got = struct.Struct("<" + tick_fmt).unpack(row_struct(TICKS["/slave/tick"]).pack(*flat))
    assert got == flat and [type(v) for v in got] == [type(v) for v in flat]
    packed = struct.pack("<" + row.fmt, *row.values(tk, ex))
    assert row.build(struct.unpack("<" + row.fmt, packed)) == (tk, ex)


def test_the_slave_servo_tells_the_station_which_force_readings_are_repeats(tmp_path):
    """The servo reads the sensor's sample numbers (`ForceSensor.read_sample`) and ticks the
    station with `fresh`: from a sensor at half its rate, every other reading is a
    repeat, in its rows (the log's /slave/tick) as the station took them."""
    import functools

    cfg = SlaveServiceConfig()
    cfg.slave.servo_rt_priority, cfg.slave.servo_cpu = 0, -2
    rows: list = []
    servo = sv.Servo(
        "slave",
        slave_layout(),
        cfg,
        4321,
        functools.partial(make_half_rate_devices, str(tmp_path / "robot.txt")),
        rows.extend,
    )
    try:
        servo.wait_ready(60.0)
        servo.go()
        t_end = time.monotonic() + 0.5
        seq = 0
        while time.monotonic() < t_end or (len(rows) < 50 and time.monotonic() < t_end + 30):
            seq += 1
            now = time.monotonic_ns()
            servo.offer(MasterToSlave(seq, now, (0, 0, 0), (0, 0, 0), 0.0, False, 99), now)
            time.sleep(0.002)
        servo.stop()
    finally:
        servo.close()
    fresh = [servo.ch.row.build(v)[0].fresh for v, _ in rows]
    assert len(fresh) >= 50 and all(type(f) is bool for f in fresh)
    # read 1 is sample 0, read 2 sample 1, read 3 sample 1 again, ...
    assert fresh == [True] + [i % 2 == 1 for i in range(1, len(fresh))]


def run_slave_network(record: str) -> None:
    """The slave's network side (a subprocess): a master's messages every millisecond, the
    handle moving down; prints the servo's pid once the robot has followed."""
    import functools

    cfg = SlaveServiceConfig()
    cfg.slave.servo_rt_priority, cfg.slave.servo_cpu = 0, -2
    servo = sv.Servo(
        "slave",
        slave_layout(),
        cfg,
        4321,
        functools.partial(make_slave_devices, record),
        lambda rows: None,
    )
    servo.wait_ready(60.0)
    servo.go()
    seq = 0
    t0 = time.monotonic_ns()
    while True:
        seq += 1
        now = time.monotonic_ns()
        z = -0.005 * (now - t0) * 1e-9
        servo.offer(MasterToSlave(seq, now, (0, 0, z), (0, 0, -0.005), 0.0, False, 99), now)
        if seq == 500:
            print(f"following {servo.pid}", flush=True)
        time.sleep(0.001)


@pytest.mark.slow
def test_slave_network_killed_the_robot_holds_and_the_servo_exits(tmp_path):
    record = tmp_path / "robot.txt"
    code = (
        f"import sys; sys.path.insert(0, {str(HERE)!r}); "
        f"from test_servo import run_slave_network; run_slave_network({str(record)!r})"
    )
    with open(tmp_path / "network.log", "w") as err:
        p = subprocess.Popen(
            [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=err, text=True
        )
    try:
        line = p.stdout.readline() if p.stdout else ""
        assert line.startswith("following"), (line, (tmp_path / "network.log").read_text())
        servo_pid = int(line.split()[1])
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        assert _wait_gone(servo_pid, 10.0)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    lines = record.read_text().splitlines()
    cmds = [float(x.split()[1]) for x in lines if x.startswith("cmd ")]
    assert len(cmds) > 100 and min(cmds) < cmds[0]  # it followed the master down
    assert "hold" in lines and lines[-1] == "close"
    # once it held for the silence, nothing more was commanded
    first_hold = lines.index("hold")
    assert not any(x.startswith("cmd ") for x in lines[first_hold:])


def test_a_servo_leaves_sched_fifo_when_its_loop_is_over():
    """After the loop (forces off, robot holding) the servo's last work (device close,
    report, the interpreter's exit) runs at normal priority, not over the other servo on
    its CPU. In a child process: this one's scheduling stays as it is."""
    code = (
        "import os\n"
        "from bridge.services.realtime import leave_realtime\n"
        "try:\n"
        "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n"
        "except OSError:\n"
        "    print('refused'); raise SystemExit\n"
        "before = os.sched_getscheduler(0)\n"
        "leave_realtime()\n"
        "print(before == os.SCHED_FIFO, os.sched_getscheduler(0) == os.SCHED_OTHER)\n"
        "leave_realtime()  # twice, or never granted: nothing to do, no error\n"
    )
    assert _in_child(code) == "True True"


def _in_child(code: str) -> str:
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout.strip()
    if out == "refused":
        pytest.skip("SCHED_FIFO is not granted here")
    return out


_IO_THREAD = (
    "import os, threading\n"
    "try:  # the highest priority asked below\n"
    "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(69))\n"
    "    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
    "except OSError:\n"
    "    print('refused'); raise SystemExit\n"
    "go = threading.Event()\n"
    "def io():  # a driver's receive thread: blocked between datagrams\n"
    "    go.wait(30)\n"
    "def policy(t):\n"
    "    return os.sched_getscheduler(t.native_id), os.sched_getparam(t.native_id).sched_priority\n"
)


def test_a_servo_raises_its_drivers_io_threads_below_itself():
    """The drivers' I/O threads (FRI's answers, Net F/T's samples) at SCHED_FIFO one below
    the servo, so the machine's load does not starve them; only the threads given (the
    ones the drivers declare), not another thread of the process; the calling thread is
    left as it is (`realtime` sets it), also when it is among them; `leave_realtime` puts
    them back once the loop is over. In a child process."""
    out = _in_child(
        _IO_THREAD + "from bridge.services.realtime import raise_io_threads\n"
        "t = threading.Thread(target=io, name='fri-30200'); t.start()\n"
        "other = threading.Thread(target=io, name='worker'); other.start()\n"
        "from bridge.services.realtime import leave_realtime\n"
        "said, ids = raise_io_threads(69, [t, threading.current_thread(), t])\n"
        "raised = policy(t) == (os.SCHED_FIFO, 69) and ids == [t]\n"
        "rest = policy(other)[0] == os.SCHED_OTHER\n"
        "caller = os.sched_getscheduler(0) == os.SCHED_OTHER\n"
        "leave_realtime(ids)  # the loop is over: they go back too\n"
        "print(said, raised, rest, caller, policy(t)[0] == os.SCHED_OTHER, sep='|')\n"
        "go.set(); t.join(); other.join()\n"
        "leave_realtime(ids)  # a thread that is gone: nothing to do, no error\n"
        "print(raise_io_threads(69, [t])[0])  # nor to raise\n"
    )
    assert out == "SCHED_FIFO 69: fri-30200|True|True|True|True\nnone"


class _DeclaresThreads:
    def __init__(self, *threads: threading.Thread | Exception) -> None:
        self.threads = threads

    def io_threads(self) -> tuple[threading.Thread, ...]:
        if self.threads and isinstance(self.threads[0], Exception):
            raise self.threads[0]
        return self.threads  # type: ignore[return-value]


def test_the_servo_raises_the_threads_its_devices_declare(monkeypatch):
    """`_realtime` hands `raise_io_threads` the threads its devices' `io_threads()` name
    (and no other), one below the servo's priority; it asks them before the servo goes to
    SCHED_FIFO, so a driver that fails to answer leaves the servo as it was. With the
    scheduler calls stubbed: the real ones are in the child-process tests above."""
    import gc
    from types import SimpleNamespace

    calls: list[tuple] = []

    def realtime(prio: int, cpu: int) -> dict[str, str]:
        calls.append(("realtime", prio))
        return {"sched": f"SCHED_FIFO {prio}"}

    def raise_io(prio: int, threads) -> tuple[str, list[threading.Thread]]:
        calls.append(("io", prio, list(threads)))
        return "raised", list(threads)

    monkeypatch.setattr(servo_proc, "realtime", realtime)
    monkeypatch.setattr(servo_proc, "raise_io_threads", raise_io)
    role = object.__new__(servo_proc.ServoRole)
    role.extras, role.io_threads = {}, []
    cfg = SimpleNamespace(servo_rt_priority=70, servo_cpu=-1, fifo_spin_us=50.0)
    fri, netft = threading.Thread(name="fri-1"), threading.Thread(name="netft-1")
    was = gc.isenabled()
    try:
        devices = [_DeclaresThreads(fri), _DeclaresThreads(), _DeclaresThreads(netft)]
        role._realtime(SimpleNamespace(spin_ns=400_000), cfg, devices)
    finally:
        gc.unfreeze()
        if was:
            gc.enable()
    assert calls == [("realtime", 70), ("io", 69, [fri, netft])]
    assert role.io_threads == [fri, netft] and role.extras["io_threads"] == "raised"
    calls.clear()
    with pytest.raises(DeviceError, match="gone"):
        role._realtime(
            SimpleNamespace(spin_ns=400_000), cfg, [_DeclaresThreads(DeviceError("gone"))]
        )
    assert calls == []  # never at FIFO
    assert gc.isenabled() == was


def test_threads_started_at_sched_fifo_keep_it_and_the_caller_returns():
    """`ammt standins` starts the simulated controller's and sensor's threads at SCHED_FIFO
    (they inherit it) and its main thread goes back to SCHED_OTHER; rt_priority 0 asks
    for nothing."""
    out = _in_child(
        _IO_THREAD + "from bridge.services.realtime import start_realtime_threads\n"
        "ts = []\n"
        "def start():\n"
        "    ts.append(threading.Thread(target=io)); ts[-1].start()\n"
        "a = start_realtime_threads(start, 60)\n"
        "b = start_realtime_threads(start, 0)\n"
        "def fails():\n"
        "    raise RuntimeError('port busy')\n"
        "try:\n"
        "    start_realtime_threads(fails, 60)\n"
        "except RuntimeError:\n"
        "    pass\n"
        "me = os.sched_getscheduler(0) == os.SCHED_OTHER  # also after a start that failed\n"
        "print(a, policy(ts[0]) == (os.SCHED_FIFO, 60), b, policy(ts[1])[0] == os.SCHED_OTHER,"
        " me, sep='|')\n"
        "go.set(); [t.join() for t in ts]\n"
    )
    assert out == "SCHED_FIFO 60|True|SCHED_OTHER (not asked)|True|True"


def test_a_full_ring_is_popped_in_parts_without_its_whole_backlog_in_memory():
    import tracemalloc

    row_fmt = shm.Record(*master_layout().row_classes).fmt
    cap = shm.RING_ROWS
    payload = bytes(range(100))

    def full_ring():
        import struct

        stride = shm._round8(struct.calcsize("<" + row_fmt + "H") + 120)
        buf = memoryview(bytearray(shm.RowRing.HEADER + cap * stride))
        ring = shm.RowRing(buf, 0, row_fmt, cap, 120)
        row = tuple(0 if c in "q?" else 0.5 for c in row_fmt.replace("3d", "ddd"))
        for i in range(cap):
            assert ring.push((i, *row[1:]), payload)
        return ring

    def peak(pop) -> tuple[int, list[int]]:
        ring = full_ring()
        seen: list[int] = []
        tracemalloc.start()
        try:
            pop(ring, seen)
            return tracemalloc.get_traced_memory()[1], seen
        finally:
            tracemalloc.stop()

    def at_once(ring, seen):
        seen += [v[0] for v, _ in ring.pop_all()]

    def in_parts(ring, seen):
        while rows := ring.pop_all(limit=64):
            seen += [v[0] for v, p in rows if p == payload]

    whole, got_whole = peak(at_once)
    parts, got_parts = peak(in_parts)
    assert got_parts == got_whole == list(range(cap))
    # the reference is the same backlog popped at once (several MB); in parts the peak is
    # about one part's (the seen list of ints aside)
    print(f"peak: at once {whole / 2**20:.1f} MB, in parts {parts / 2**20:.2f} MB")
    assert parts < whole / 10, (parts, whole)
