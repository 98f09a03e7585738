"""The ATI Net F/T driver against the RDT stand-in, end to end over UDP on 127.0.0.1."""

from __future__ import annotations

import logging
import re
import socket
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from devices.interfaces import DeviceError, ForceSensor
from devices.netft import (
    CMD_SET_SOFTWARE_BIAS,
    CMD_START_REALTIME,
    CMD_STOP,
    NetFTSensor,
    RdtRecord,
    pack_record,
    pack_request,
    unpack_record,
    unpack_request,
)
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
    s.open()
    assert sim.streaming and sim.commands == [(CMD_START_REALTIME, 0)]
    s.close()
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
    """A hand-driven peer: duplicates and reordered records are dropped, a far-behind
    sequence is a restart (no gap), a datagram of two records counts both, junk is counted."""

    def rec(seq, fz):
        return pack_record(RdtRecord(seq, seq, 0, 0, 0, fz, 0, 0, 0))

    script = [
        rec(9000, 1),
        rec(9001, 2),
        rec(9001, 9),
        rec(8999, 9),
        rec(9004, 4),
        b"junk",
        rec(9005, 5) + rec(9006, 6),
        rec(3, 7),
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
            assert wait_until(lambda: s.samples == 6)
            assert s.read() == (0.0, 0.0, 7.0)
            stats = s.stats()
            assert (
                stats["gaps"],
                stats["missed"],
                stats["late"],
                stats["restarts"],
                stats["bad_packets"],
            ) == (1, 2, 2, 1, 1)
        th.join(1.0)


def test_stats_report_the_rate(sim):
    with NetFTSensor(LOCAL, sim.port) as s:
        assert wait_until(lambda: s.samples > 200)
        stats = s.stats()
        assert set(stats) >= {"samples", "gaps", "missed", "status_errors", "rate_hz"}
        assert 300 < stats["rate_hz"] < 3000  # the stand-in streams at 1 kHz
        assert stats["age_ms"] < 100
