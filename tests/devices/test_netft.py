"""The ATI Net F/T driver against the RDT stand-in, end to end over UDP on 127.0.0.1: the wire
format, the stream (gaps, late records, restarts, buffered mode, ft_sequence), and the frames
(sensor frame on the flange to the base frame, the lever arm's torque, the tool's weight and
the bias). Every socket takes a free port; waits poll a condition, never a fixed time."""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from readings import settled_number

from devices.fri.kinematics import HOME, IiwaKinematics
from devices.interfaces import (
    DeviceError,
    FlangePoseSource,
    ForceSensor,
    NewSample,
    SlaveReadings,
)
from devices.netft import (
    CMD_SET_SOFTWARE_BIAS,
    CMD_START_BUFFERED,
    CMD_START_REALTIME,
    CMD_STOP,
    NetFTSensor,
    RdtRecord,
    pack_record,
    pack_request,
    rpy_matrix,
    unpack_record,
    unpack_request,
)
from sim_backends.environments import LinearSpring
from sim_backends.standins.netft import SimNetFT

LOCAL = "127.0.0.1"


def wait_until(pred, timeout: float = 2.0) -> bool:
    """Poll `pred` every millisecond; generous timeouts, since the box is small and busy."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.001)
    return pred()


def close_to(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCAL, 0))
        return s.getsockname()[1]


class Value:
    """A force the test changes while the stand-in streams it."""

    def __init__(self, v=(0.0, 0.0, 0.0)) -> None:
        self.v = v

    def __call__(self):
        return self.v


@pytest.fixture
def sim():
    with SimNetFT() as s:
        yield s


# ------------------------------------------------------------------------------ wire format


def test_request_bytes_match_the_protocol():
    assert pack_request(CMD_START_REALTIME) == bytes.fromhex("1234 0002 00000000")
    assert pack_request(CMD_STOP) == bytes.fromhex("1234 0000 00000000")
    assert pack_request(CMD_SET_SOFTWARE_BIAS) == bytes.fromhex("1234 0042 00000000")
    assert pack_request(3, 0x01020304) == bytes.fromhex("1234 0003 01020304")
    assert unpack_request(bytes.fromhex("1234 0002 0000000a")) == (2, 10)
    with pytest.raises(ValueError, match="header"):
        unpack_request(bytes.fromhex("4321 0002 00000000"))
    with pytest.raises(ValueError, match="8 bytes"):
        unpack_request(bytes.fromhex("1234 0002 0000"))


def test_record_bytes_match_the_protocol():
    rec = RdtRecord(1, 0x10203040, 0x80000000, -1, 1_000_000, -2_000_000, 2, 0, -(2**31))
    wire = bytes.fromhex(
        "00000001 10203040 80000000 ffffffff 000f4240 ffe17b8000000002 00000000 80000000"
    )
    assert len(wire) == 36
    assert pack_record(rec) == wire
    assert unpack_record(wire) == rec
    assert unpack_record(b"\x00" * 5 + wire, offset=5) == rec


u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)


@given(st.tuples(u32, u32, u32, i32, i32, i32, i32, i32, i32))
def test_record_round_trips(fields):
    rec = RdtRecord(*fields)
    assert unpack_record(pack_record(rec)) == rec


@given(st.integers(0, 2**16 - 1), u32)
def test_request_round_trips(command, count):
    assert unpack_request(pack_request(command, count)) == (command, count)


# ------------------------------------------------------------------------------ the driver


def test_is_a_force_sensor_and_checks_its_arguments():
    assert isinstance(NetFTSensor(), ForceSensor)
    with pytest.raises(ValueError, match="counts_per_force"):
        NetFTSensor(counts_per_force=0)
    with pytest.raises(ValueError, match="timeout_s"):
        NetFTSensor(timeout_s=-1)
    with pytest.raises(ValueError, match="port"):
        NetFTSensor(port=0)


@pytest.mark.parametrize("cpf,cpt", [(1e6, 1e6), (1000.0, 2500.0)])
def test_read_converts_counts_to_newtons(cpf, cpt):
    force, torque = (1.5, -2.25, 9.81), (0.125, -0.3, 0.05)
    with SimNetFT(
        counts_per_force=cpf,
        counts_per_torque=cpt,
        force_fn=lambda: force,
        torque_fn=lambda: torque,
    ) as sim:
        with NetFTSensor(
            LOCAL, sim.port, counts_per_force=cpf, counts_per_torque=cpt, bias_on_open=False
        ) as s:
            assert close_to(s.read(), force, 0.5 / cpf + 1e-12)
            assert close_to(s.torque(), torque, 0.5 / cpt + 1e-12)
            assert close_to(s.wrench(), force + torque, 0.5 / min(cpf, cpt) + 1e-12)
            assert all(type(c) is float for c in s.read())


def test_read_returns_the_newest_sample(sim):
    f = Value((0.0, 0.0, 1.0))
    sim.force_fn = f
    with NetFTSensor(LOCAL, sim.port, bias_on_open=False) as s:
        assert close_to(s.read(), (0.0, 0.0, 1.0), 1e-6)
        f.v = (0.0, 0.0, 3.0)
        assert wait_until(lambda: close_to(s.read(), (0.0, 0.0, 3.0), 1e-6))


def test_read_sample_numbers_each_sample_and_repeats_the_number_of_a_repeat(sim):
    """The sample number is the record's ft_sequence: it moves on with the stream (7000 /
    rate a record) and stands still while nothing arrives, which is what tells the slave a
    repeated reading from a new one (`NewSample`)."""
    sim.force_fn = Value((0.0, 0.0, 2.0))
    with NetFTSensor(LOCAL, sim.port, bias_on_open=False, timeout_s=30.0) as s:
        f, n0 = s.read_sample()
        assert close_to(f, (0.0, 0.0, 2.0), 1e-6) and f == s.read()
        assert wait_until(lambda: s.read_sample()[1] > n0)
        sim.stall()
        n1 = settled_number(lambda: s.read_sample()[1])
        new = NewSample()
        assert new(n1)  # a first number is new
        assert not new(s.read_sample()[1]) and not new(s.read_sample()[1])
        sim.resume()
        assert wait_until(lambda: new(s.read_sample()[1]))


def test_new_sample_without_numbers_takes_every_reading_as_new():
    new = NewSample()
    assert all(new(None) for _ in range(3))
    assert new(5) and not new(5) and new(6) and new(5)  # any change of number is new


def test_slave_readings_are_fresh_only_when_both_devices_moved_on():
    """Each device's tracker sees every period's number, also when the other one already
    made the period a repeat: a sensor sample first read in a period whose position was a
    repeat is a repeat the next period."""
    positions = iter([1, 1, 2, 3, 3])  # the robot repeats in periods 2 and 5
    forces = iter([10, 11, 11, 12, 13])  # the sensor in period 3

    class Robot:
        def read_position(self):
            return (0.0, 0.0, 0.0), next(positions)

    class Sensor:
        def read_sample(self):
            return (0.0, 0.0, 1.0), next(forces)

    readings = SlaveReadings(Robot(), Sensor())  # type: ignore[arg-type]
    assert [readings()[2] for _ in range(5)] == [True, False, False, True, False]


def test_bias_tares_force_and_torque(sim):
    offset = (0.3, -0.2, 0.5)
    f = Value(offset)
    sim.force_fn = f
    sim.torque_fn = lambda: (0.01, 0.02, -0.03)
    with NetFTSensor(LOCAL, sim.port) as s:  # bias_on_open: tared at open
        assert close_to(s.read(), (0.0, 0.0, 0.0), 1e-6)
        assert close_to(s.torque(), (0.0, 0.0, 0.0), 1e-6)
        f.v = (offset[0], offset[1], offset[2] + 4.0)
        assert wait_until(lambda: close_to(s.read(), (0.0, 0.0, 4.0), 1e-6))
        n = s.samples  # bias() averages the newest bias_samples: let them all be new
        assert wait_until(lambda: s.samples > n + s.bias_samples)
        s.bias()
        assert close_to(s.read(), (0.0, 0.0, 0.0), 1e-6)
    with NetFTSensor(LOCAL, sim.port, bias_on_open=False) as s:
        assert close_to(s.read(), (0.3, -0.2, 4.5), 1e-6)  # the tare is the driver's own


def test_bias_with_noise_tares_to_within_the_noise():
    with SimNetFT(force_fn=lambda: (0.3, -0.2, 0.5), noise_std=0.01, seed=3) as sim:
        with NetFTSensor(LOCAL, sim.port) as s:
            assert wait_until(lambda: s.stats()["samples"] > 50)
            assert all(abs(c) < 0.1 for c in s.read())  # 10 sigma of the difference


def test_device_bias_sends_0x42_and_the_sensor_tares_itself(sim):
    sim.force_fn = lambda: (1.0, 2.0, 3.0)
    with NetFTSensor(LOCAL, sim.port, bias_on_open=False) as s:
        assert close_to(s.read(), (1.0, 2.0, 3.0), 1e-6)
        s.send_device_bias()
        assert sim.wait_command(CMD_SET_SOFTWARE_BIAS)
        assert wait_until(lambda: close_to(s.read(), (0.0, 0.0, 0.0), 1e-6))


def test_a_sample_count_request_gets_exactly_that_many(sim):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
        c.bind((LOCAL, 0))
        c.settimeout(1.0)
        c.sendto(pack_request(CMD_START_REALTIME, 5), (LOCAL, sim.port))
        recs = [unpack_record(c.recv(64)) for _ in range(5)]
        c.settimeout(0.1)  # 100 sample periods of silence
        with pytest.raises(TimeoutError):
            c.recv(64)
    seqs = [r.rdt_sequence for r in recs]
    assert seqs == list(range(seqs[0], seqs[0] + 5))
    assert not sim.streaming
    assert sim.commands == [(CMD_START_REALTIME, 5)]


def test_a_sequence_gap_is_detected_counted_and_logged_once(sim, caplog):
    caplog.set_level(logging.WARNING, logger="devices.netft")
    with NetFTSensor(LOCAL, sim.port) as s:
        assert wait_until(lambda: s.samples > 10)
        assert (s.gaps, s.missed) == (0, 0)
        sim.skip_sequence(7)
        assert wait_until(lambda: s.gaps == 1)
        assert s.missed == 7
        sim.drop_every = 20
        assert wait_until(lambda: s.gaps >= 3)
    stats = s.stats()  # after close: the counters stay, and the thread no longer moves them
    assert stats["missed"] == 7 + (stats["gaps"] - 1)  # every drop is one missed number
    assert stats["late"] == 0
    warnings = [r for r in caplog.records if "missed" in r.getMessage()]
    assert len(warnings) == 1
    assert "7 sample(s) missed" in warnings[0].getMessage()


def test_nonzero_status_words_are_counted(sim):
    with NetFTSensor(LOCAL, sim.port) as s:
        assert s.status_errors == 0
        sim.status = 0x80010000
        assert wait_until(lambda: s.status_errors > 3)
        assert s.stats()["last_status"] == 0x80010000
        s.read()  # a status word is reported, not fatal


def test_a_stalled_stream_raises_within_the_timeout_and_recovers(sim):
    with NetFTSensor(LOCAL, sim.port, timeout_s=0.1) as s:
        s.read()
        sim.stall()
        t0 = time.monotonic()
        with pytest.raises(DeviceError) as e:
            while time.monotonic() - t0 < 3.0:
                s.read()
                time.sleep(0.001)
        elapsed = time.monotonic() - t0
        assert 0.08 <= elapsed < 0.6  # not before the timeout (less a period), not long after
        m = re.fullmatch(r"Net F/T stream stalled: no sample for (\d+) ms", str(e.value))
        assert m and 100 <= int(m.group(1)) < 600
        with pytest.raises(DeviceError):
            s.torque()
        sim.resume()
        assert wait_until(lambda: _reads(s))


def _reads(s: NetFTSensor) -> bool:
    try:
        s.read()
        return True
    except DeviceError:
        return False


def test_close_stops_the_stream_and_is_safe_twice(sim):
    s = NetFTSensor(LOCAL, sim.port)
    assert s.io_threads() == ()
    s.open()
    assert sim.streaming and sim.commands == [(CMD_START_REALTIME, 0)]
    # its receive thread is the one the servo raises to real-time priority
    (t,) = s.io_threads()
    assert t.is_alive() and t.name.startswith("netft-")
    s.close()
    assert s.io_threads() == () and not t.is_alive()
    assert sim.wait_command(CMD_STOP)
    assert wait_until(lambda: not sim.streaming)
    sent = sim.sent
    time.sleep(0.05)
    assert sim.sent == sent
    s.close()
    with pytest.raises(DeviceError, match="not open"):
        s.read()


def test_leaving_the_with_block_by_an_exception_stops_the_stream(sim):
    with pytest.raises(KeyError), NetFTSensor(LOCAL, sim.port):
        raise KeyError("boom")
    assert sim.wait_command(CMD_STOP)


def test_reopen_after_close(sim):
    s = NetFTSensor(LOCAL, sim.port)
    with s:
        s.read()
    with s:
        assert s.samples >= 1
        s.read()


def test_nothing_listening_gives_a_one_line_device_error():
    port = free_udp_port()
    t0 = time.monotonic()
    with pytest.raises(DeviceError) as e:
        NetFTSensor(LOCAL, port, connect_timeout_s=1.0).open()
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"no answer from Net F/T at 127.0.0.1:{port}")
    assert time.monotonic() - t0 < 1.5


def test_a_silent_peer_times_out_with_a_one_line_device_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mute:
        mute.bind((LOCAL, 0))
        port = mute.getsockname()[1]
        t0 = time.monotonic()
        with pytest.raises(DeviceError) as e:
            NetFTSensor(LOCAL, port, connect_timeout_s=0.3).open()
        assert time.monotonic() - t0 >= 0.3
        assert str(e.value) == f"no answer from Net F/T at 127.0.0.1:{port} within 0.3 s"
        mute.settimeout(0.1)  # the stop was sent before open() raised
        got = []
        while True:
            try:
                got.append(unpack_request(mute.recv(64))[0])
            except TimeoutError:
                break
        assert got[0] == CMD_START_REALTIME and got[-1] == CMD_STOP  # stops what it started


def test_datagrams_from_anyone_but_the_sensor_are_ignored(sim):
    sim.force_fn = lambda: (0.0, 0.0, 1.0)
    with (
        NetFTSensor(LOCAL, sim.port, bias_on_open=False) as s,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue,
    ):
        rogue.bind((LOCAL, 0))
        bad = pack_record(RdtRecord(10**6, 0, 0, 0, 0, 999_000_000, 0, 0, 0))
        for _ in range(20):
            rogue.sendto(bad, s.local_address)
        n = s.samples
        assert wait_until(lambda: s.samples > n + 20)
        assert close_to(s.read(), (0.0, 0.0, 1.0), 1e-6)
        assert (s.gaps, s.restarts, s.bad_packets) == (0, 0, 0)


def test_scripted_sensor_late_records_restarts_and_buffered_packets():
    """A hand-driven peer: duplicates and reordered records are dropped, a new stream (rdt
    back at 1, ft on) is a restart (no gap), a straggler of the old stream after the restart
    is late (not a gap), a datagram of two records counts both, junk is counted."""

    def rec(seq, ft, fz):
        return pack_record(RdtRecord(seq, ft, 0, 0, 0, fz, 0, 0, 0))

    script = [
        rec(9000, 70_000, 1),
        rec(9001, 70_007, 2),
        rec(9001, 70_007, 9),  # duplicate
        rec(8999, 69_993, 9),  # reordered: older than what we have
        rec(9004, 70_028, 4),  # two lost: a gap
        b"junk",
        rec(9005, 70_035, 5) + rec(9006, 70_042, 6),  # a buffered datagram
        rec(1, 70_100, 7),  # a new stream: a restart, not a gap
        rec(9007, 70_049, 9),  # a straggler of the old stream: late, not a gap
        rec(2, 70_107, 8),
    ]
    # open() blocks until the first record, so the peer answers from its own thread
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind((LOCAL, 0))
        peer.settimeout(2.0)

        def serve():
            _, addr = peer.recvfrom(64)
            for d in script:
                peer.sendto(d, addr)

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        with NetFTSensor(
            LOCAL, peer.getsockname()[1], counts_per_force=1.0, bias_on_open=False, timeout_s=5.0
        ) as s:
            assert wait_until(lambda: s.samples == 7)
            assert s.read() == (0.0, 0.0, 8.0)
            stats = s.stats()
            assert (
                stats["gaps"],
                stats["missed"],
                stats["late"],
                stats["restarts"],
                stats["bad_packets"],
                stats["datagrams"],
            ) == (1, 2, 3, 1, 1, 9)
            got = [(r.rdt_sequence, r.ft_sequence, r.fz) for r in s.drain()]
            assert got == [
                (9000, 70_000, 1.0),
                (9001, 70_007, 2.0),
                (9004, 70_028, 4.0),
                (9005, 70_035, 5.0),
                (9006, 70_042, 6.0),
                (1, 70_100, 7.0),
                (2, 70_107, 8.0),
            ]
            assert s.drain() == []
            assert stats["ft_step"] == 7
        th.join(1.0)


def test_stats_report_the_rate(sim):
    with NetFTSensor(LOCAL, sim.port) as s:
        assert wait_until(lambda: s.samples > 200)
        stats = s.stats()
        assert set(stats) >= {"samples", "gaps", "missed", "status_errors", "rate_hz"}
        assert 300 < stats["rate_hz"] < 3000  # the stand-in streams at 1 kHz
        assert stats["age_ms"] < 100


# ------------------------------------------------------------------------------ frames


def rot(axis, deg: float) -> np.ndarray:
    """The rotation by `deg` about `axis` (Rodrigues), written independently of the driver."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1.0 - math.cos(t)) * K @ K


HOME_R = IiwaKinematics("iiwa14").fk(HOME)[1]
FLANGES = {  # flange rotations in the base frame
    "home (z down)": HOME_R,
    "home tilted 35 deg about x": rot((1, 0, 0), 35.0) @ HOME_R,
    "general": rot((0.3, -0.5, 0.8), 120.0),
    "on its side": rot((0, 1, 0), 90.0),
}


class FlangePose:
    """A robot's flange pose that a test moves: the driver's `robot` and the stand-in's
    `flange_fn` read the same one, as the slave's drivers and the stand-ins read one
    simulated robot."""

    def __init__(self, R=HOME_R, p=(0.6, 0.0, 0.6)) -> None:
        self.R = np.asarray(R, dtype=float)
        self.p = np.asarray(p, dtype=float)

    def __call__(self):
        return self.p, self.R

    def flange_pose(self):
        return tuple(self.p), tuple(tuple(r) for r in self.R)


class Contact:
    """An object the tool presses: a linear spring half-space (`sim_backends.environments`)
    and where the tool is; `contact_fn` of the stand-in."""

    def __init__(self, env, point) -> None:
        self.env, self.point = env, tuple(point)

    def force(self):
        return self.env.force(self.point, (0.0, 0.0, 0.0))

    def __call__(self):
        return self.force(), self.point


def mean_wrench(s: NetFTSensor, n: int = 50, frame: str = "base") -> np.ndarray:
    """The mean of n records' compensated wrench in one frame (drain(), frames()), taken
    after the records that may have been on their way when the test changed something."""
    k = s.samples
    assert wait_until(lambda: s.samples > k + 3)
    s.drain()
    got: list = []
    assert wait_until(lambda: got.extend(s.drain()) or len(got) >= n)
    i = 0 if frame == "sensor" else 1
    return np.array([s.frames(r)[i] for r in got[:n]]).mean(axis=0)


def test_rpy_matrix_is_rz_ry_rx_in_degrees():
    assert np.allclose(rpy_matrix(0, 0, 90), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(rpy_matrix(90, 0, 0), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    expect = rot((0, 0, 1), 30) @ rot((0, 1, 0), -20) @ rot((1, 0, 0), 10)
    assert np.allclose(rpy_matrix(10, -20, 30), expect, atol=1e-12)


def test_the_home_flange_points_down_and_pressing_down_reads_negative_fz():
    """At the iiwa's home pose the flange is diag(-1, 1, -1): the table pushing the tool up
    reads negative Fz in the sensor frame and +z in the base frame."""
    assert np.allclose(HOME_R, np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    pose = FlangePose(HOME_R)
    table = Contact(LinearSpring(k=500.0, surface=0.59), (0.6, 0.0, 0.58))  # 10 mm in
    with SimNetFT(flange_fn=pose, contact_fn=table) as sim:
        with NetFTSensor(LOCAL, sim.port, robot=pose, bias_on_open=False) as s:
            assert close_to(table.force(), (0.0, 0.0, 5.0), 1e-9)
            ws, wb = s.wrenches()
            assert close_to(ws[:3], (0.0, 0.0, -5.0), 1e-5)
            assert close_to(wb[:3], (0.0, 0.0, 5.0), 1e-5)
            assert close_to(s.read(), (0.0, 0.0, 5.0), 1e-5)
            assert s.stats()["pose"] == "robot flange"


@pytest.mark.parametrize("flange", ["home (z down)", "home tilted 35 deg about x", "general"])
def test_a_tilted_contact_reads_the_objects_world_force(flange):
    """A surface whose normal is tilted from the sensor's axis: the stand-in reports the
    object's force in the sensor frame (mounted at 45 deg yaw, 10 deg pitch on the flange),
    the driver turns it back into the base frame: the object's force within the noise."""
    R_BF = FLANGES[flange]
    pose = FlangePose(R_BF)
    mount = (0.0, 10.0, 45.0)
    n = np.array([0.4, -0.3, 1.0])
    n /= np.linalg.norm(n)
    tip = np.array([0.6, 0.0, 0.4])
    obj = Contact(LinearSpring(k=400.0, normal=tuple(n), surface=float(n @ tip) + 0.01), tip)
    f_obj = np.array(obj.force())
    assert abs(np.linalg.norm(f_obj) - 4.0) < 1e-9
    with SimNetFT(
        flange_fn=pose,
        contact_fn=obj,
        mount_rpy_deg=mount,
        mount_offset=(0.0, 0.0, 0.03),
        noise_std=0.01,
        seed=5,
    ) as sim:
        with NetFTSensor(LOCAL, sim.port, robot=pose, mount_rpy_deg=mount, bias_on_open=False) as s:
            R_BS = R_BF @ rot((0, 0, 1), 45.0) @ rot((0, 1, 0), 10.0)
            assert np.allclose(s.sensor_rotation(), R_BS, atol=1e-12)
            assert np.allclose(s.read(), f_obj, atol=0.06)  # 6 sigma of one sample
            assert np.allclose(mean_wrench(s)[:3], f_obj, atol=0.01)
            f_s = np.array(s.sensor_wrench()[:3])
            assert np.allclose(f_s, R_BS.T @ f_obj, atol=0.06)  # sent in the sensor frame
            assert np.linalg.norm(f_s - f_obj) > 1.0  # which is not the base frame


def test_a_contact_off_the_sensors_axis_produces_torque():
    """The probe tip 30 mm off the sensor's axis and 100 mm out: a force along the axis
    has a lever arm; the calibration's counts per torque reach both ends."""
    pose = FlangePose(FLANGES["home tilted 35 deg about x"])
    offset = np.array([0.0, 0.0, 0.035])
    R_BF, p_BF = pose.R, pose.p
    r_s = np.array([0.03, 0.0, 0.1])  # contact point from the sensor origin, sensor frame
    tip = p_BF + R_BF @ (offset + r_s)
    axis = R_BF[:, 2]  # the sensor's z (mount identity) in the base frame
    obj = Contact(
        LinearSpring(k=300.0, normal=tuple(-axis), surface=float(-axis @ tip) + 0.01), tip
    )
    f_b = np.array(obj.force())
    t_s_expect = np.cross(r_s, R_BF.T @ f_b)
    assert np.linalg.norm(t_s_expect) > 0.05
    cal = dict(counts_per_force=2e5, counts_per_torque=5e6)
    with SimNetFT(flange_fn=pose, contact_fn=obj, mount_offset=tuple(offset), **cal) as sim:
        with NetFTSensor(
            LOCAL, sim.port, robot=pose, mount_offset=tuple(offset), bias_on_open=False, **cal
        ) as s:
            ws, wb = s.wrenches()
            assert np.allclose(ws[3:], t_s_expect, atol=1e-6)
            assert np.allclose(wb[3:], np.cross(tip - (p_BF + R_BF @ offset), f_b), atol=1e-6)
            assert np.allclose(s.torque(), wb[3:], atol=1e-9)
            assert np.allclose(s.sensor_pose()[0], p_BF + R_BF @ offset, atol=1e-12)
        # a calibration that does not match the sensor's reads the wrong torque
        with NetFTSensor(LOCAL, sim.port, robot=pose, bias_on_open=False) as s:
            assert np.linalg.norm(np.array(s.sensor_wrench()[3:]) - t_s_expect) > 0.05


TOOL = dict(tool_mass=0.8, tool_com=(0.012, -0.006, 0.05))
OFFSET = (1.2, -0.7, 2.5, 0.03, -0.02, 0.01)


def test_a_static_tool_reads_zero_at_other_poses_after_bias_and_compensation():
    """A 0.8 kg tool with its centre of mass off the axis, on a transducer with an offset:
    biased with the tool free at one pose, it reads ~0 force and torque at others; without
    the compensation its weight shows."""
    pose = FlangePose(FLANGES["home (z down)"])
    with SimNetFT(flange_fn=pose, offset=OFFSET, noise_std=0.01, seed=2, **TOOL) as sim:
        with NetFTSensor(LOCAL, sim.port, robot=pose, **TOOL) as s:  # biased at open
            assert np.allclose(mean_wrench(s), 0.0, atol=0.01)
            for name in ("on its side", "general", "home tilted 35 deg about x"):
                pose.R = FLANGES[name]
                w = mean_wrench(s)
                assert np.allclose(s.wrench()[:3], 0.0, atol=0.06)  # one sample: its noise
                assert np.allclose(w[:3], 0.0, atol=0.01), (name, w)
                assert np.allclose(w[3:], 0.0, atol=1e-3), (name, w)
                assert np.allclose(mean_wrench(s, frame="sensor"), 0.0, atol=0.01)
            # the sensor's own tare (0x42) taken here, then another pose: still ~0
            s.send_device_bias()
            assert sim.wait_command(CMD_SET_SOFTWARE_BIAS)
            pose.R = FLANGES["home (z down)"]
            # the stand-in tares on one sample: its noise (0.01 N) stays in the zero
            assert wait_until(lambda: np.allclose(mean_wrench(s), 0.0, atol=0.05))
        pose.R = FLANGES["home (z down)"]
        sim.bias_counts = (0,) * 6
        with NetFTSensor(LOCAL, sim.port, robot=pose) as s:  # no tool configured
            assert np.allclose(mean_wrench(s), 0.0, atol=0.01)
            pose.R = FLANGES["on its side"]
            w = mean_wrench(s)
            weight = 0.8 * 9.80665
            assert abs(np.linalg.norm(w[:3]) - math.sqrt(2) * weight) < 0.05  # down to sideways


def test_bias_removes_the_expected_tool_weight_not_the_reading():
    """Biased at a tilted pose, the zero is the offset alone: the tool's weight is what the
    model says it is at each pose (the raw reading minus the tare is the weight)."""
    pose = FlangePose(FLANGES["general"])
    with SimNetFT(flange_fn=pose, offset=OFFSET, **TOOL) as sim:
        with NetFTSensor(LOCAL, sim.port, robot=pose, **TOOL) as s:
            assert np.allclose(s.tare, OFFSET, atol=1e-5)
            pose.R = FLANGES["home (z down)"]
            assert wait_until(
                lambda: np.allclose(np.array(s.raw_wrench()) - OFFSET, s.tool_load(), atol=1e-5)
            )
            assert np.allclose(s.tool_load()[:3], (0.0, 0.0, 0.8 * 9.80665), atol=1e-9)


def test_without_a_robot_pose_the_sensor_frame_is_the_mount_in_the_base_frame():
    with SimNetFT(force_fn=lambda: (1.0, 0.0, 0.0)) as sim:
        with NetFTSensor(LOCAL, sim.port, mount_rpy_deg=(0, 0, 90), bias_on_open=False) as s:
            assert s.stats()["pose"].startswith("none")
            assert close_to(s.read(), (0.0, 1.0, 0.0), 1e-6)
            assert close_to(s.sensor_wrench()[:3], (1.0, 0.0, 0.0), 1e-6)
        robot_without_pose = object()
        with NetFTSensor(LOCAL, sim.port, robot=robot_without_pose, bias_on_open=False) as s:
            assert close_to(s.read(), (1.0, 0.0, 0.0), 1e-6)


def test_mounting_and_tool_options_are_checked():
    with pytest.raises(ValueError, match="mount_rpy_deg"):
        NetFTSensor(mount_rpy_deg=(0.0, 1.0))
    with pytest.raises(ValueError, match="tool_com"):
        NetFTSensor(tool_com=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="tool_mass"):
        NetFTSensor(tool_mass=-1.0)
    with pytest.raises(ValueError, match="gravity"):
        NetFTSensor(gravity="down")


def test_an_unknown_flange_pose_fails_open_with_a_device_error(sim):
    class NotYet:
        def flange_pose(self):
            raise DeviceError("FRI robot is not open (no controller message yet)")

    with pytest.raises(DeviceError, match="not open"):
        NetFTSensor(LOCAL, sim.port, robot=NotYet()).open()
    assert sim.wait_command(CMD_STOP)  # what it started, it stopped


# ------------------------------------------------------------------------------ streams


def _records(c: socket.socket, n: int) -> list[RdtRecord]:
    out: list[RdtRecord] = []
    while len(out) < n:
        data = c.recv(65536)
        out += [unpack_record(data, off) for off in range(0, len(data), 36)]
    return out


def test_every_start_request_begins_a_stream_at_1_and_ft_sequence_runs_at_7khz(sim):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
        c.bind((LOCAL, 0))
        c.settimeout(2.0)
        c.sendto(pack_request(CMD_START_REALTIME, 5), (LOCAL, sim.port))
        first = _records(c, 5)
        c.sendto(pack_request(CMD_START_REALTIME, 5), (LOCAL, sim.port))
        second = _records(c, 5)
    assert [r.rdt_sequence for r in first] == [1, 2, 3, 4, 5]
    assert [r.rdt_sequence for r in second] == [1, 2, 3, 4, 5]
    fts = [r.ft_sequence for r in first + second]
    steps = np.diff(fts)
    # 7000 Hz / 1000 Hz; a stand-in thread descheduled for long skips whole periods
    assert all(steps[i] % 7 == 0 and steps[i] >= 7 for i in (0, 1, 2, 3, 5, 6, 7, 8))
    assert sum(steps[i] == 7 for i in (0, 1, 2, 3, 5, 6, 7, 8)) >= 6
    assert steps[4] >= 1  # never reset: the internal counter ran on between the streams


def test_ft_sequence_wraps_around_and_the_driver_follows():
    with SimNetFT(ft_start=2**32 - 100) as sim:
        with NetFTSensor(LOCAL, sim.port) as s:
            assert wait_until(lambda: s.samples > 60)
            st = s.stats()
            assert (st["gaps"], st["late"], st["restarts"]) == (0, 0, 0)
            assert st["ft_step"] > 0 and st["ft_step"] % 7 == 0


def test_a_restart_of_the_stream_is_seen_as_a_restart_not_a_gap(sim):
    with NetFTSensor(LOCAL, sim.port) as s:
        assert wait_until(lambda: s.samples > 30)
        r0, streams = s.restarts, sim.streams  # (open()'s repeated start may restart too)
        s.restart_stream()
        assert sim.wait_command(CMD_START_REALTIME, n=streams + 1)
        assert wait_until(lambda: s.restarts == r0 + 1 and s.samples > 60)
        n = s.samples
        assert wait_until(lambda: s.samples > n + 20)
        got = s.drain()  # every record since open(), in order
        st = s.stats()
        assert (st["gaps"], st["missed"], st["late"]) == (0, 0, 0)
        assert sim.streams == streams + 1
    seqs = [r.rdt_sequence for r in got]
    k = len(seqs) - 1 - seqs[::-1].index(1)  # where the newest stream begins
    assert k > 30 and seqs[k - 1] > 30
    assert seqs[k:] == list(range(1, len(seqs) - k + 1))
    assert seqs[:k][-30:] == list(range(seqs[k - 1] - 29, seqs[k - 1] + 1))
    fts = [r.ft_sequence for r in got]
    assert all(b > a for a, b in zip(fts, fts[1:], strict=False))  # never reset


def test_buffered_mode_delivers_every_record_in_order():
    with SimNetFT(buffer_size=5, force_fn=lambda: (0.0, 0.0, 1.0)) as sim:
        with NetFTSensor(LOCAL, sim.port, buffered=True, bias_on_open=False) as s:
            assert sim.commands[0] == (CMD_START_BUFFERED, 0) and sim.buffered
            got: list = []
            assert wait_until(lambda: got.extend(s.drain()) or len(got) >= 200)
            st = s.stats()
            assert (st["gaps"], st["missed"], st["late"], st["restarts"]) == (0, 0, 0, 0)
            assert st["samples"] == 5 * st["datagrams"]  # five records a datagram, all taken
            assert close_to(s.read(), (0.0, 0.0, 1.0), 1e-6)
    seqs = [r.rdt_sequence for r in got]
    assert seqs == list(range(1, len(seqs) + 1))  # every record, in order, from 1
    steps = np.diff([r.ft_sequence for r in got])  # 7 a record, or whole periods skipped
    assert np.all(steps % 7 == 0) and np.all(steps > 0) and np.mean(steps == 7) > 0.9
    assert sim.sent == 5 * sim.datagrams


def test_a_counted_buffered_request_ends_with_a_partial_buffer(sim):
    sim.buffer_size = 5
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
        c.bind((LOCAL, 0))
        c.settimeout(2.0)
        c.sendto(pack_request(CMD_START_BUFFERED, 12), (LOCAL, sim.port))
        sizes = [len(c.recv(65536)) // 36 for _ in range(3)]
    assert sizes == [5, 5, 2]
    assert wait_until(lambda: not sim.streaming)


def test_a_lost_buffered_datagram_is_one_gap_of_its_records():
    with SimNetFT(buffer_size=4, drop_every=40) as sim:
        with NetFTSensor(LOCAL, sim.port, buffered=True) as s:
            assert wait_until(lambda: s.gaps >= 2)
    st = s.stats()
    assert st["missed"] == 4 * st["gaps"] and st["late"] == 0


# ------------------------------------------------------------------------------ the stand-ins


def test_the_slave_standins_report_in_the_sensor_frame_with_the_configured_calibration():
    """The runner's Net F/T stand-in on the simulated iiwa at home: biased with the tool
    free, then the object raised 5 mm into the tool, the driver on the same flange pose reads
    the object's force in the world frame; the stand-in sends it in the sensor frame with the
    lever arm's torque, the configured counts per torque, the tool's weight and the
    transducer's offset."""
    from sim_backends.standins.runner import SENSOR_OFFSET, SlaveStandins

    tool = (0.02, 0.0, 0.1)  # the probe tip off the flange's axis
    tip, _ = IiwaKinematics("iiwa14", tool).fk(HOME)
    opts = dict(
        counts_per_force=5e5,
        counts_per_torque=2e6,
        mount_rpy_deg=(0.0, 0.0, 30.0),
        mount_offset=(0.0, 0.0, 0.04),
        tool_mass=0.3,
        tool_com=(0.01, 0.0, 0.03),
    )
    free = tuple(tip - (0.0, 0.0, 0.005))  # world origin: the object's surface 5 mm below
    hw = SlaveStandins(
        fri_port=free_udp_port(), netft_port=0, tool=tool, origin=free, noise_std=0.0, **opts
    )
    assert hw.netft.counts_per_torque == 2e6 and hw.netft.offset == SENSOR_OFFSET

    class OnTheSimulatedRobot:
        def flange_pose(self):
            return hw._flange_pose()

    with hw.netft:  # the FRI stand-in's robot stays at home, unstarted
        assert hw._force_now() == (0.0, 0.0, 0.0)
        with NetFTSensor(LOCAL, hw.netft.port, robot=OnTheSimulatedRobot(), **opts) as s:
            assert close_to(s.read(), (0.0, 0.0, 0.0), 1e-5)
            hw.origin = tuple(tip + (0.0, 0.0, 0.005))  # the object 5 mm into the tool
            f_world = np.array(hw._force_now())
            assert f_world[2] > 0.5 and np.allclose(f_world[:2], 0.0)
            assert wait_until(lambda: np.allclose(s.read(), f_world, atol=1e-5))
            R_BS = np.array(s.sensor_rotation())
            f_s = R_BS.T @ f_world
            assert f_s[2] < 0  # pressing down: negative Fz in the sensor frame
            r_s = rot((0, 0, 1), 30.0).T @ (np.array(tool) - (0.0, 0.0, 0.04))  # lever arm
            t_s = np.cross(r_s, f_s)
            assert np.linalg.norm(t_s) > 1e-3
            ws = np.array(s.sensor_wrench())
            assert np.allclose(ws, np.concatenate((f_s, t_s)), atol=2e-6)
            raw = np.array(s.raw_wrench())
            assert np.allclose(raw, ws + np.array(s.tool_load()) + SENSOR_OFFSET, atol=2e-6)


def test_fri_flange_pose_is_the_measured_joints_forward_kinematics():
    """`FRIRobot.flange_pose()` against the simulated controller at home: the flange (not
    the tool point) in the base frame, rotated diag(-1, 1, -1)."""
    from devices.fri.driver import FRIRobot
    from sim_backends.standins.fri import SimKukaController

    port = free_udp_port()
    with SimKukaController(client_port=port, send_period_ms=2) as sim:
        host, cport = sim.bind  # where the simulated controller sends from
        robot = FRIRobot(
            port=port,
            controller_host=host,
            controller_port=cport,
            tool=(0.0, 0.0, 0.05),
            origin=(0.6, 0.0, 0.5),
        )
        with robot:
            p, R = robot.flange_pose()
            assert isinstance(robot, FlangePoseSource)
    p_home, R_home = IiwaKinematics("iiwa14").fk(HOME)
    assert np.allclose(p, p_home, atol=1e-6) and np.allclose(R, R_home, atol=1e-6)
    assert np.allclose(R, np.diag([-1.0, 1.0, -1.0]), atol=1e-6)
