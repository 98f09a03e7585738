"""The clock estimate from the pair's echoes (`bridge.wire.timesync`) and the stations' echo."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bridge.control.params import ControlParams
from bridge.control.station import MasterStation, SlaveStation
from bridge.wire.messages import MasterToSlave, SlaveToMaster
from bridge.wire.timesync import MIN_SAMPLES, ClockSync


def exchanges(
    n: int,
    offset_ns: float,
    drift_ppm: float = 0.0,
    d_out_ms=lambda rng: 50.0,
    d_in_ms=lambda rng: 50.0,
    period_ms: float = 2.2,
    seed: int = 0,
    t0_ns: float = 2e13,
):
    """(t1, t2, t3, t4) of `n` exchanges seen by A (own) about B (peer), B's clock =
    A's * (1 + drift) + offset; the last one's true offset."""
    rng = np.random.default_rng(seed)
    rate = 1.0 + drift_ppm * 1e-6

    def peer(t_a: float) -> float:
        return t_a * rate + offset_ns

    rows = []
    t_a = t0_ns
    for i in range(n):
        t1 = t0_ns + i * period_ms * 1e6
        arr_b = t1 + d_out_ms(rng) * 1e6
        send_b = arr_b + rng.uniform(0, 2e6)  # the peer's hold until its next send
        t4 = send_b + d_in_ms(rng) * 1e6
        rows.append((int(t1), int(peer(arr_b)), int(peer(send_b)), int(t4)))
        t_a = t4
    return rows, peer(t_a) - t_a, t_a


@settings(max_examples=40, deadline=None)
@given(
    offset_s=st.floats(-1e4, 1e4),
    drift_ppm=st.floats(-100, 100),
    d_ms=st.floats(0.05, 500.0),
)
@example(offset_s=0.0, drift_ppm=-100.0, d_ms=491.0)  # timed at t4: 50.09 us off
def test_symmetric_path_gives_the_offset_and_both_delays(offset_s, drift_ppm, d_ms):
    rows, true_off, t_end = exchanges(
        4000, offset_s * 1e9, drift_ppm, lambda r: d_ms, lambda r: d_ms
    )
    cs = ClockSync("m2s")
    for r in rows:
        assert cs.add(*r)
    est = cs.estimate()
    assert est is not None
    # within 50 us: the estimate's own rounding and the drift over the fit's last bin
    assert est.offset_at(t_end) == pytest.approx(true_off, abs=5e4)
    assert est.drift_ppm == pytest.approx(drift_ppm, abs=1.0)
    rep = cs.report()
    assert rep.m2s_ms_p50 == pytest.approx(d_ms, abs=0.05 + abs(drift_ppm) * 1e-6 * 9e3)
    assert rep.s2m_ms_p50 == pytest.approx(d_ms, abs=0.05 + abs(drift_ppm) * 1e-6 * 9e3)
    assert rep.rtt_ms_min == pytest.approx(2 * d_ms, abs=0.01)


def test_jitter_on_both_ways_leaves_the_estimate_unbiased():
    def jittered(r):
        return 50.0 + r.normal(0.0, 5.0)

    rows, true_off, t_end = exchanges(20_000, 3.7e9, 20.0, jittered, jittered, seed=3)
    cs = ClockSync("s2m")
    for r in rows:
        cs.add(*r)
    est = cs.estimate()
    assert est is not None
    assert abs(est.offset_at(t_end) - true_off) < 0.5e6
    rep = cs.report()
    assert rep.m2s_ms_p50 == pytest.approx(50.0, abs=1.0)
    assert rep.s2m_ms_p50 == pytest.approx(50.0, abs=1.0)


def test_an_asymmetric_path_biases_the_offset_by_half_the_difference():
    """What no two-way method can see, stated: 80 ms out and 20 ms back reads as 50 / 50,
    with the offset off by 30 ms; the round trip is still right."""
    rows, true_off, t_end = exchanges(3000, 1e9, 0.0, lambda r: 80.0, lambda r: 20.0)
    cs = ClockSync("m2s")
    for r in rows:
        cs.add(*r)
    est = cs.estimate()
    assert est is not None
    assert est.offset_at(t_end) - true_off == pytest.approx(30e6, abs=1e4)
    rep = cs.report()
    assert rep.rtt_ms_min == pytest.approx(100.0, abs=0.01)
    assert rep.m2s_ms_p50 == pytest.approx(50.0, abs=0.01)


def test_exchanges_that_cannot_be_real_are_refused_and_counted():
    cs = ClockSync("m2s")
    assert not cs.add(0, 0, 10, 20)  # no echo yet: not counted as a reject
    assert cs.rejected == 0
    assert not cs.add(100, 200, 300, 50)  # negative round trip
    assert not cs.add(1, 2, 3, 10**12 + 1)  # a round trip of over 10 s
    assert not cs.add(1000, 10**9, 10**9 - 10**8, 2000)  # the peer "sent" 100 ms before
    assert cs.rejected == 3
    assert cs.estimate() is None


def test_no_estimate_before_a_few_exchanges_and_none_after_reset():
    rows, _, _ = exchanges(MIN_SAMPLES, 2e9)
    cs = ClockSync("m2s")
    for r in rows[:-1]:
        cs.add(*r)
    assert cs.estimate() is None
    assert cs.report().offset_ms is None
    cs.add(*rows[-1])
    est = cs.estimate()
    assert est is not None and est.offset_ns == pytest.approx(2e9, abs=5e4)
    cs.reset()
    assert cs.estimate() is None and cs.report().m2s_ms_p50 is None


def test_to_own_undoes_the_offset_and_drift():
    rows, _, t_end = exchanges(6000, -7e9, 50.0)
    cs = ClockSync("s2m")
    for r in rows:
        cs.add(*r)
    est = cs.estimate()
    assert est is not None
    t_peer = (t_end - 3e9) * (1 + 50e-6) - 7e9
    assert est.to_own(t_peer) == pytest.approx(t_end - 3e9, abs=1e5)


def test_ClockSync_names_a_direction():
    with pytest.raises(ValueError, match="m2s or s2m"):
        ClockSync("out")


def _s2m(seq: int, t_send: int) -> SlaveToMaster:
    return SlaveToMaster(seq, t_send, 0.0, 0, 0, False, 0.0, 0.0, (0.0, 0.0, 0.0), 0, 7)


def test_the_master_station_echoes_the_newest_message_taken():
    st_m = MasterStation(ControlParams(), 1e-3, boot=1, send_every=2)
    p = (0.0, 0.0, 0.0)
    st_m.step(1_000_000, p, p, None)
    assert st_m.sent is not None and (st_m.sent.t_echo_ns, st_m.sent.t_echo_rx_ns) == (0, 0)
    st_m.step(2_000_000, p, p, _s2m(1, 555), arrival_ns=1_900_000)
    assert st_m.sent is None  # send_every=2
    st_m.step(3_000_000, p, p, None)
    assert (st_m.sent.t_echo_ns, st_m.sent.t_echo_rx_ns) == (555, 1_900_000)
    # the simulator passes no arrival: the message arrived at the tick
    st_m.step(4_000_000, p, p, _s2m(2, 777))
    st_m.step(5_000_000, p, p, None)
    assert (st_m.sent.t_echo_ns, st_m.sent.t_echo_rx_ns) == (777, 4_000_000)
    back = MasterToSlave.from_wire(st_m.sent.to_wire())
    assert (back.t_echo_ns, back.t_echo_rx_ns) == (777, 4_000_000)


def test_the_slave_station_echoes_also_while_it_holds():
    st_s = SlaveStation(ControlParams(), 1 / 450)
    m = MasterToSlave(1, 123, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, False, 9)
    st_s.tick(10_000_000, (0.0, 0.0, 0.0), 0.0, m, master_silent=True, arrival_ns=9_000_000)
    assert st_s.sent is not None
    assert (st_s.sent.t_echo_ns, st_s.sent.t_echo_rx_ns) == (123, 9_000_000)


def test_seconds_of_congestion_one_way_do_not_move_the_estimate():
    """A queue fills on the way out for 5 s (up to 2 s deep): those exchanges are lopsided,
    and the seconds whose best round trip is far above the rest are left out."""

    count = iter(range(10**6))

    def out_ms(r):
        i = next(count)
        return 50.0 + (min(2000.0, (i - 4000) * 1.0) if 4000 <= i < 6300 else 0.0)

    rows, true_off, t_end = exchanges(9000, 1.5e9, 0.0, out_ms, lambda r: 50.0)
    cs = ClockSync("m2s")
    for r in rows:
        cs.add(*r)
    est = cs.estimate()
    assert est is not None
    assert abs(est.offset_at(t_end) - true_off) < 1e5  # 0.1 ms
