"""The netem-like link shim (`bridge.wire.link`) on virtual time, its wall-clock pump
(`bridge.net.transport.ShimPump`) and the link query parser.

Statistical tests are seeded (so never flaky) and their tolerances come from the sample size:
each bound is 5 standard errors of the estimator under the configured model, so a correct
shim passes with any seed except with probability ~6e-7 per bound, and a shim that is off by
more than a few percent fails.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.net.transport import ShimPump, parse_link_query
from bridge.wire.link import JITTER_DISTRIBUTIONS, LinkSettings, LinkShim

MS = 1_000_000  # ns
N = 20_000  # messages in the statistical tests, one every 1 ms


# --------------------------------------------------------------------------- helpers


def drain(shim: LinkShim) -> list[tuple[int, object]]:
    """Every message still in the shim with its exact release time, in release order.
    The schedule depends only on the send() calls, so draining after sending everything
    gives the same times as popping along the way."""
    out = []
    while (t := shim.next_due_ns()) is not None:
        out.extend((t, m) for m in shim.pop_due(t))
    return out


def run(
    settings: LinkSettings, n: int = N, seed: int = 0, period_ns: int = MS, size: int = 64
) -> tuple[LinkShim, list[tuple[int, int, int]]]:
    """Send message i = (i, t_send) at i * period; return the shim and the deliveries as
    (release time, i, t_send) in release order."""
    shim: LinkShim = LinkShim(settings, seed=seed)
    for i in range(n):
        shim.send(i * period_ns, (i, i * period_ns), size=size)
    return shim, [(t, i, ts) for t, (i, ts) in drain(shim)]


def delays_in_send_order(out) -> np.ndarray:
    """Delays (ms) of the deliveries sorted by send index."""
    return np.array([(t - ts) / MS for t, _, ts in sorted(out, key=lambda r: r[1])])


def lost_mask(out, n: int = N) -> np.ndarray:
    got = np.zeros(n, dtype=bool)
    for _, i, _ in out:
        got[i] = True
    return ~got


def run_lengths(mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in mask."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(m)
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


def se_prop(p: float, n: int) -> float:
    """Standard error of a proportion estimated from n independent trials."""
    return math.sqrt(p * (1 - p) / n)


# --------------------------------------------------------------------------- delay, jitter, loss


def test_delay_jitter_loss_statistics():
    s = LinkSettings(delay_ms=50, jitter_ms=5, loss=0.1)
    shim, out = run(s, seed=1)
    d = delays_in_send_order(out)
    n_ok = len(d)
    loss = 1 - n_ok / N
    # Loss: N independent Bernoulli(0.1) trials -> SE = sqrt(p(1-p)/N) = 0.00212, 5 SE = 0.011.
    assert abs(loss - 0.1) < 5 * se_prop(0.1, N)
    # Mean delay: n_ok ~ 18000 iid normal delays with sigma = 5 ms -> SE(mean) = 5/sqrt(n_ok)
    # = 0.037 ms, 5 SE = 0.19 ms (the clamp at 0 is 10 sigma away and never acts).
    assert abs(d.mean() - 50.0) < 5 * 5.0 / math.sqrt(n_ok)
    # Std: for normal data SE(s) = sigma / sqrt(2 (n - 1)) = 0.026 ms, 5 SE = 0.13 ms.
    assert abs(d.std(ddof=1) - 5.0) < 5 * 5.0 / math.sqrt(2 * (n_ok - 1))
    # Independent jitter: lag-1 autocorrelation ~ 0 with SE 1/sqrt(n).
    r1 = np.corrcoef(d[:-1], d[1:])[0, 1]
    assert abs(r1) < 5 / math.sqrt(n_ok)
    assert shim.counters() == {
        "sent": N,
        "dropped": N - n_ok,
        "duplicated": 0,
        "reordered": 0,
        "delivered": n_ok,
        "in_flight": 0,
        "queue_dropped": 0,
        "rate_dropped": 0,
    }


def test_constant_delay_is_exact():
    _, out = run(LinkSettings(delay_ms=50), n=1000)
    assert [(t - ts) for t, _, ts in out] == [50 * MS] * 1000
    assert [i for _, i, _ in out] == list(range(1000))


def test_correlated_jitter_keeps_std():
    shim, out = run(LinkSettings(delay_ms=50, jitter_ms=5, jitter_corr=0.9), seed=2)
    d = delays_in_send_order(out)
    assert len(d) == N
    r1 = np.corrcoef(d[:-1], d[1:])[0, 1]
    # Lag-1 autocorrelation of an AR(1) with rho = 0.9: SE(r1) ~ sqrt((1 - rho^2)/n)
    # = sqrt(0.19/20000) = 0.0031, 5 SE = 0.015.
    assert abs(r1 - 0.9) < 5 * math.sqrt((1 - 0.81) / N)
    # Std of a Gaussian AR(1): Var(s^2) ~ 2 sigma^4 (1 + rho^2) / (n (1 - rho^2)), so
    # SE(s) ~ sigma / sqrt(2n) * sqrt((1 + rho^2)/(1 - rho^2)) = 0.025 * 3.09 = 0.077 ms,
    # 5 SE = 0.39 ms. netem's own rule (z = rho z + (1 - rho) e) would shrink the std to
    # 5 * sqrt((1 - rho)/(1 + rho)) = 1.15 ms, far outside.
    se_s = 5.0 / math.sqrt(2 * N) * math.sqrt((1 + 0.81) / (1 - 0.81))
    assert abs(d.std(ddof=1) - 5.0) < 5 * se_s
    # mean: the AR(1) inflates the variance of the mean by (1 + rho)/(1 - rho) = 19
    assert abs(d.mean() - 50.0) < 5 * 5.0 * math.sqrt(19 / N)


def test_uniform_jitter_keeps_std_and_bounds():
    _, out = run(LinkSettings(delay_ms=50, jitter_ms=5, jitter_dist="uniform"), seed=3)
    d = delays_in_send_order(out)
    # Uniform: kurtosis 9/5, Var(s^2) = (mu4 - sigma^4)/n = 0.8 sigma^4 / n, so
    # SE(s) = sigma sqrt(0.8) / (2 sqrt(n)) = 0.016 ms, 5 SE = 0.079 ms.
    assert abs(d.std(ddof=1) - 5.0) < 5 * 5.0 * math.sqrt(0.8) / (2 * math.sqrt(N))
    assert abs(d.mean() - 50.0) < 5 * 5.0 / math.sqrt(N)
    half = 5.0 * math.sqrt(3.0)  # a uniform with std 5 spans +-5 sqrt(3)
    assert d.min() >= 50 - half - 1e-6 and d.max() <= 50 + half + 1e-6
    assert d.min() < 50 - 0.99 * half and d.max() > 50 + 0.99 * half


def test_pareto_jitter_keeps_std():
    _, out = run(LinkSettings(delay_ms=50, jitter_ms=5, jitter_dist="pareto"), seed=4)
    d = delays_in_send_order(out)
    # The shim uses Pareto(a=3) (x >= 1, mean 3/2, var 3/4), shifted to zero mean and
    # scaled to the configured std: delay = 50 + 5 (X - 1.5) / sqrt(0.75). Map back to X.
    x = np.sort(1.5 + (d - 50.0) / 5.0 * math.sqrt(0.75))
    assert x.min() >= 1.0 - 1e-6  # so never below 50 - 5 * 0.577 ms
    # Kolmogorov-Smirnov against Pareto(3), F(x) = 1 - x^-3: sqrt(n) D < 1.95 is the 0.1 %
    # critical value; a wrong scale (e.g. the unnormalised variate) gives sqrt(n) D ~ 25.
    n = len(x)
    f = 1.0 - np.maximum(x, 1.0) ** -3.0
    k = np.arange(1, n + 1)
    ks = max((k / n - f).max(), (f - (k - 1) / n).max()) * math.sqrt(n)
    assert ks < 1.95
    # The mean has a finite variance: 5 SE = 5 * 5 / sqrt(n).
    assert abs(d.mean() - 50.0) < 5 * 5.0 / math.sqrt(n)
    # The sample std of a Pareto(3) is useless as an estimator: its square has infinite
    # variance (the fourth moment diverges), e.g. seed 4 gives 11.2 ms and seed 8 4.57 ms
    # for a true 5 ms. The shape being fixed, the std is scale * sqrt(0.75) with
    # scale = 5 / sqrt(0.75), so check the scale through the quartiles, whose SE is finite:
    # SE(q_p) = sqrt(p (1 - p) / n) / f_D(q_p), f_D(q) = f_X(x_p) / scale, f_X(x) = 3 x^-4,
    # x_p = (1 - p)^(-1/3): 0.0087 ms for p = 1/4 and 0.037 ms for p = 3/4.
    scale = 5.0 / math.sqrt(0.75)
    q = {}
    for p in (0.25, 0.75):
        xp = (1 - p) ** (-1 / 3)
        se = math.sqrt(p * (1 - p) / n) * scale / (3 * xp**-4)
        q[p] = (np.percentile(d, 100 * p), 50.0 + scale * (xp - 1.5), se)
        assert abs(q[p][0] - q[p][1]) < 5 * se, p
    # the std implied by the IQR, with the (conservative) SE of the IQR <= SE1 + SE3
    iqr_x = 4 ** (1 / 3) - (4 / 3) ** (1 / 3)
    implied_std = (q[0.75][0] - q[0.25][0]) / iqr_x * math.sqrt(0.75)
    se_std = (q[0.25][2] + q[0.75][2]) / iqr_x * math.sqrt(0.75)
    assert abs(implied_std - 5.0) < 5 * se_std


@pytest.mark.parametrize("dist", JITTER_DISTRIBUTIONS)
@pytest.mark.parametrize("corr", [0.0, 0.9])
def test_jitter_never_gives_a_negative_delay(dist, corr):
    # 1 ms delay with 5 ms jitter: without the clamp a large share would be negative
    shim, out = run(
        LinkSettings(delay_ms=1, jitter_ms=5, jitter_dist=dist, jitter_corr=corr), n=5000, seed=5
    )
    d = np.array([t - ts for t, _, ts in out])
    assert len(d) == 5000
    assert d.min() >= 0
    assert (d == 0).mean() > 0.1  # the clamp did act
    assert shim.reordered == 0


@pytest.mark.parametrize(
    "rho",
    [
        0.0,
        0.9,  # regression: the AR(1) state starts from its stationary distribution
    ],
)
def test_first_message_jitter_has_configured_std(rho):
    # Across 2000 seeds the first message's delay should have the configured 5 ms std:
    # SE(s) = 5 / sqrt(2 * 2000) = 0.079 ms, 5 SE = 0.40 ms.
    s = LinkSettings(delay_ms=50, jitter_ms=5, jitter_corr=rho)
    first = []
    for seed in range(2000):
        shim: LinkShim = LinkShim(s, seed=seed)
        shim.send(0, 0)
        first.append(shim.next_due_ns() / MS)
    assert abs(np.std(first, ddof=1) - 5.0) < 5 * 5.0 / math.sqrt(2 * 2000)


# --------------------------------------------------------------------------- duplicate, reorder


def test_duplicate_rate():
    p = 0.2
    shim, out = run(LinkSettings(delay_ms=10, jitter_ms=1, duplicate=p), seed=6)
    ids = np.bincount([i for _, i, _ in out], minlength=N)
    assert set(np.unique(ids)) == {1, 2}  # nothing lost, at most one copy
    dup = (ids == 2).mean()
    # N Bernoulli(0.2) trials: 5 SE = 5 sqrt(0.16 / 20000) = 0.014.
    assert abs(dup - p) < 5 * se_prop(p, N)
    assert shim.duplicated == int((ids == 2).sum())
    assert shim.delivered == len(out) == N + shim.duplicated
    # each copy has its own delay: with 1 ms jitter the two copies almost never coincide
    times: dict[int, list[int]] = {}
    for t, i, _ in out:
        times.setdefault(i, []).append(t)
    pairs = [v for v in times.values() if len(v) == 2]
    assert np.mean([a != b for a, b in pairs]) > 0.99


def test_reorder_rate_and_overtaking():
    p = 0.1
    shim, out = run(LinkSettings(delay_ms=50, reorder=p), seed=7)
    assert len(out) == N
    d = {i: t - ts for t, i, ts in out}
    skipped = sorted(i for i, v in d.items() if v == 0)
    assert all(v in (0, 50 * MS) for v in d.values())
    # N Bernoulli(0.1) trials: 5 SE = 5 sqrt(0.09 / 20000) = 0.011.
    assert abs(len(skipped) / N - p) < 5 * se_prop(p, N)
    assert shim.reordered == len(skipped)
    # Overtaking: a message that skipped the delay arrives before the earlier-sent ones
    # still in flight (those sent in the last 50 ms that did not skip).
    pos = {i: k for k, (_, i, _) in enumerate(out)}
    for i in skipped:
        if i < 60:
            continue
        overtaken = [j for j in range(i - 49, i) if d[j] > 0 and pos[j] > pos[i]]
        assert overtaken, i
        assert len(overtaken) == sum(d[j] > 0 for j in range(i - 49, i))
    # so the arrival order is not the send order
    order = [i for _, i, _ in out]
    inversions = sum(a > b for a, b in zip(order, order[1:], strict=False))
    assert inversions > 0.5 * len(skipped)


def test_reorder_with_duplicates_counts_copies():
    shim, out = run(LinkSettings(delay_ms=20, duplicate=0.5, reorder=0.5), n=4000, seed=8)
    assert shim.delivered == len(out) == 4000 + shim.duplicated
    zero = sum(1 for t, _, ts in out if t == ts)
    assert shim.reordered == zero
    # every copy is reordered independently: p = 0.5 over ~6000 copies, 5 SE ~ 0.032
    assert abs(zero / len(out) - 0.5) < 5 * se_prop(0.5, len(out))


# --------------------------------------------------------------------------- rate limit


def test_rate_limit_spaces_a_burst():
    size, rate_kbps = 125, 100.0  # 125 bytes * 8 / 100 kbit/s = 10 ms per message
    tx_ns = size * 8 / (rate_kbps * 1e3) * 1e9
    # a queue bound above the burst's 490 ms, so nothing is dropped (tests/wire/
    # test_link_safety.py checks the default bound, which drops the oldest)
    shim: LinkShim = LinkShim(LinkSettings(rate_kbps=rate_kbps, max_queue_ms=60_000), seed=0)
    for i in range(50):
        shim.send(0, i, size=size)  # a burst: all at t = 0
    out = drain(shim)
    assert [m for _, m in out] == list(range(50))
    times = np.array([t for t, _ in out])
    assert abs(times[0] - tx_ns) <= 1  # the first leaves when it is fully on the wire
    assert np.all(np.abs(np.diff(times) - tx_ns) <= 1)
    assert abs(times[-1] - 50 * tx_ns) <= 50


def test_rate_limit_with_delay_and_odd_size():
    size, rate_kbps = 64, 7.0  # 73.14 ms per message
    tx_ns = size * 8 / (rate_kbps * 1e3) * 1e9
    shim: LinkShim = LinkShim(LinkSettings(delay_ms=30, rate_kbps=rate_kbps), seed=0)
    for i in range(20):
        shim.send(i * MS, i, size=size)  # 1 ms apart: far faster than the link
    times = np.array([t for t, _ in drain(shim)])
    assert abs(times[0] - (tx_ns + 30 * MS)) <= 1
    assert np.all(np.abs(np.diff(times) - tx_ns) <= 1)


def test_rate_limit_idle_link_adds_only_transmission_time():
    size, rate_kbps = 125, 100.0  # 10 ms per message, sent every 25 ms: never queues
    _, out = run(LinkSettings(rate_kbps=rate_kbps), n=100, period_ns=25 * MS, size=size)
    assert [t - ts for t, _, ts in out] == [10 * MS] * 100


# --------------------------------------------------------------------------- correlated loss


def test_correlated_loss_comes_in_longer_runs():
    # loss = 0.5 is where netem's correlation rule keeps the rate (the correlated uniform
    # stays centred on 0.5), so the two runs have the same loss rate.
    corr_out = run(LinkSettings(loss=0.5, loss_corr=0.5), seed=9)[1]
    ind_out = run(LinkSettings(loss=0.5), seed=9)[1]
    lc, li = lost_mask(corr_out), lost_mask(ind_out)
    # same rate: each within 5 SE of 0.5; for the correlated one the SE is inflated by the
    # mean run length (~3 here), so allow 5 * sqrt(3) SE.
    assert abs(li.mean() - 0.5) < 5 * se_prop(0.5, N)
    assert abs(lc.mean() - 0.5) < 5 * math.sqrt(3) * se_prop(0.5, N)

    # Independent loss: P(lost | previous lost) = p, estimated from ~10000 pairs with
    # SE = sqrt(p(1-p)/n_lost) = 0.005; correlated loss must be well above it.
    def p_ll(mask):
        return mask[1:][mask[:-1]].mean(), int(mask[:-1].sum())

    pi, ni = p_ll(li)
    pc, _ = p_ll(lc)
    assert abs(pi - li.mean()) < 5 * se_prop(0.5, ni)
    assert pc > li.mean() + 10 * se_prop(0.5, ni)
    # Mean run length: independent 1 / (1 - p) = 2; geometric runs have std sqrt(p)/(1-p)
    # = 1.41, over ~5000 runs SE = 0.02.
    ri, rc = run_lengths(li), run_lengths(lc)
    assert abs(ri.mean() - 1 / (1 - li.mean())) < 5 * 1.41 / math.sqrt(len(ri))
    assert rc.mean() > ri.mean() + 10 * 1.41 / math.sqrt(len(ri))
    assert rc.max() > ri.max()


def test_correlated_loss_runs_longer_than_independent_at_its_measured_rate():
    # Compare with independent loss at the rate actually measured (the configured 0.3,
    # within 5 SE inflated sqrt(10)x for the correlation).
    lc = lost_mask(run(LinkSettings(loss=0.3, loss_corr=0.5), seed=10)[1])
    pc = lc.mean()
    assert abs(pc - 0.3) < 5 * math.sqrt(10) * se_prop(0.3, N)
    li = lost_mask(run(LinkSettings(loss=pc), seed=10)[1])
    assert abs(li.mean() - pc) < 5 * se_prop(pc, N)
    ri, rc = run_lengths(li), run_lengths(lc)
    # independent runs are geometric: mean 1/(1-p), std sqrt(p)/(1-p); 5 SE over len(ri)
    sd = math.sqrt(pc) / (1 - pc)
    assert abs(ri.mean() - 1 / (1 - pc)) < 5 * sd / math.sqrt(len(ri))
    assert rc.mean() > 1 / (1 - pc) + 5 * sd / math.sqrt(len(rc))


def test_correlated_loss_keeps_the_configured_rate():
    lc = lost_mask(run(LinkSettings(loss=0.1, loss_corr=0.5), seed=11)[1])
    # 5 SE, with the SE inflated 10x in variance for the correlation: 5 * sqrt(10) * 0.0021
    # = 0.034, generous.
    assert abs(lc.mean() - 0.1) < 5 * math.sqrt(10) * se_prop(0.1, N)


# --------------------------------------------------------------------------- settings


@pytest.mark.parametrize("name", ["delay_ms", "jitter_ms", "rate_kbps"])
@pytest.mark.parametrize("bad", [-1.0, -1e-9, math.nan, math.inf, "5", None], ids=repr)
def test_settings_reject_bad_non_negative_numbers(name, bad):
    with pytest.raises(ValueError, match=name):
        LinkSettings(**{name: bad})


def test_settings_reject_huge_delay():
    LinkSettings(delay_ms=60_000)
    with pytest.raises(ValueError, match="delay_ms"):
        LinkSettings(delay_ms=60_001)


@pytest.mark.parametrize("name", ["jitter_corr", "loss", "loss_corr", "duplicate", "reorder"])
@pytest.mark.parametrize(
    "bad", [-0.1, -1e-12, 1.0000001, 2, math.nan, math.inf, "0.5", None], ids=repr
)
def test_settings_reject_bad_probabilities(name, bad):
    with pytest.raises(ValueError, match=name):
        LinkSettings(**{name: bad})


@pytest.mark.parametrize("name", ["loss", "duplicate", "reorder"])
def test_settings_accept_probability_bounds(name):
    for v in (0, 0.0, 0.5, 1, 1.0):
        assert getattr(LinkSettings(**{name: v}), name) == v


@pytest.mark.parametrize("name", ["jitter_corr", "loss_corr"])
def test_settings_correlations_are_below_one(name):
    for v in (0, 0.0, 0.5, 0.999):
        assert getattr(LinkSettings(**{name: v}), name) == v
    for v in (1, 1.0):  # a correlation of 1 would freeze the process (no jitter, all or none)
        with pytest.raises(ValueError, match=name):
            LinkSettings(**{name: v})


@pytest.mark.parametrize("bad", ["gauss", "Normal", "", None, 1])
def test_settings_reject_unknown_jitter_dist(bad):
    with pytest.raises(ValueError, match="jitter_dist"):
        LinkSettings(jitter_dist=bad)


def test_replace_validates_and_rejects_unknown_names():
    s = LinkSettings(delay_ms=10)
    s2 = s.replace(jitter_ms=2, loss=0.1)
    assert (s2.delay_ms, s2.jitter_ms, s2.loss) == (10, 2, 0.1)
    assert s.jitter_ms == 0  # the original is unchanged
    with pytest.raises(ValueError, match="delay_msec"):
        s.replace(delay_msec=5)
    with pytest.raises(ValueError, match="bogus") as ei:
        s.replace(delay_ms=5, bogus=1, zzz=2)
    assert "zzz" in str(ei.value)
    with pytest.raises(ValueError, match="loss"):
        s.replace(loss=1.5)
    with pytest.raises(ValueError, match="jitter_dist"):
        s.replace(jitter_dist="cauchy")


def test_settings_dict_and_passthrough():
    assert LinkSettings().passthrough
    assert not LinkSettings(delay_ms=1).passthrough
    s = LinkSettings(delay_ms=5, jitter_dist="uniform")
    assert LinkSettings(**s.as_dict()) == s


def test_settings_change_applies_to_later_messages():
    shim: LinkShim = LinkShim(LinkSettings(delay_ms=50), seed=0)
    for i in range(10):
        shim.send(i * MS, ("a", i))
    shim.settings = LinkSettings(delay_ms=5)
    for i in range(10, 20):
        shim.send(i * MS, ("b", i))
    shim.settings = shim.settings.replace(loss=1.0)
    for i in range(20, 30):
        shim.send(i * MS, ("c", i))
    shim.settings = LinkSettings(delay_ms=1, jitter_ms=0.5)
    for i in range(30, 40):
        shim.send(i * MS, ("d", i))
    out = drain(shim)
    got = {m: t for t, m in out}
    assert all(got[("a", i)] == i * MS + 50 * MS for i in range(10))  # queued ones keep theirs
    assert all(got[("b", i)] == i * MS + 5 * MS for i in range(10, 20))
    assert not any(k[0] == "c" for k in got)
    assert shim.dropped == 10
    d_late = [got[("d", i)] - i * MS for i in range(30, 40)]
    assert len(set(d_late)) > 1 and all(0 <= d < 5 * MS for d in d_late)
    # the "b" messages overtake the earlier "a" ones still in flight
    order = [m for _, m in out]
    assert order.index(("b", 10)) < order.index(("a", 9))


# --------------------------------------------------------------------------- pop_due, seeds

MESSY = LinkSettings(
    delay_ms=20,
    jitter_ms=8,
    jitter_dist="pareto",
    jitter_corr=0.3,
    loss=0.05,
    duplicate=0.05,
    reorder=0.05,
    rate_kbps=2000,
)


def _send_messy(seed: int, n: int = 3000) -> LinkShim:
    shim: LinkShim = LinkShim(MESSY, seed=seed)
    for i in range(n):
        shim.send(i * 700_000, i, size=100)  # every 0.7 ms
    return shim


def test_pop_due_in_release_order_and_never_early():
    schedule = drain(_send_messy(seed=12))  # the exact (release time, msg) list
    release = [t for t, _ in schedule]
    assert release == sorted(release)
    shim = _send_messy(seed=12)
    polls: list[int] = []
    popped: list[tuple[int, int]] = []  # (index of the poll, msg)
    t = 0
    rng = np.random.default_rng(0)
    while shim.next_due_ns() is not None:
        t += int(rng.integers(1, 3 * MS))  # irregular polling
        nxt = shim.next_due_ns()
        batch = shim.pop_due(t)
        assert bool(batch) == (nxt <= t)
        assert shim.next_due_ns() is None or shim.next_due_ns() > t  # nothing due is left
        popped.extend((len(polls), m) for m in batch)
        polls.append(t)
    assert len(polls) > 100
    # the same messages in the same order as the exact schedule ...
    assert [m for _, m in popped] == [m for _, m in schedule]
    # ... each popped by the first poll at or after its release: never early, never held
    for (k, _), r in zip(popped, release, strict=True):
        assert r <= polls[k]
        assert k == 0 or polls[k - 1] < r


def test_pop_due_before_anything_is_due():
    shim: LinkShim = LinkShim(LinkSettings(delay_ms=10), seed=0)
    assert shim.pop_due(10**15) == [] and shim.next_due_ns() is None
    shim.send(0, "x")
    assert shim.pop_due(10 * MS - 1) == []
    assert shim.next_due_ns() == 10 * MS
    assert shim.pop_due(10 * MS) == ["x"]
    assert shim.counters()["in_flight"] == 0


LINKS = st.builds(
    LinkSettings,
    delay_ms=st.sampled_from([0.0, 0.3, 5.0]),
    jitter_ms=st.sampled_from([0.0, 0.5, 3.0]),
    jitter_dist=st.sampled_from(JITTER_DISTRIBUTIONS),
    jitter_corr=st.sampled_from([0.0, 0.6]),
    loss=st.sampled_from([0.0, 0.2]),
    loss_corr=st.sampled_from([0.0, 0.5]),
    duplicate=st.sampled_from([0.0, 0.3]),
    reorder=st.sampled_from([0.0, 0.2]),
    rate_kbps=st.sampled_from([0.0, 300.0]),
    queue_limit=st.sampled_from([3, 100_000]),
    max_queue_ms=st.sampled_from([0.5, 50.0]),
)


@settings(max_examples=150, deadline=None)
@given(
    link=LINKS,
    seed=st.integers(0, 2**32 - 1),
    sends=st.lists(st.tuples(st.integers(1, 8), st.integers(20, 200)), max_size=120),
)
def test_popping_only_from_the_next_due_time_changes_nothing(link, seed, sends):
    """The simulator's master pops only once `next_due_ns()` has come (caching it after
    every send and pop): the same messages at the same polls, and the same counters, as
    popping at every poll."""
    every: LinkShim = LinkShim(link, seed=seed)
    lazy: LinkShim = LinkShim(link, seed=seed)
    got_every: list[tuple[int, object]] = []
    got_lazy: list[tuple[int, object]] = []
    due = math.inf
    t = 0
    for i, (gap, size) in enumerate(sends):
        for _ in range(gap):  # polls every 0.25 ms between sends
            t += 250_000
            got_every.extend((t, m) for m in every.pop_due(t))
            if t >= due:
                got_lazy.extend((t, m) for m in lazy.pop_due(t))
                nxt = lazy.next_due_ns()
                due = math.inf if nxt is None else nxt
        every.send(t, i, size=size)
        lazy.send(t, i, size=size)
        nxt = lazy.next_due_ns()
        due = math.inf if nxt is None else nxt
    assert got_lazy == got_every
    assert lazy.counters() == every.counters()
    assert drain(lazy) == drain(every)


def test_same_seed_same_schedule():
    a = drain(_send_messy(seed=13))
    b = drain(_send_messy(seed=13))
    c = drain(_send_messy(seed=14))
    assert a == b
    assert a != c
    assert len(a) > 2500


# --------------------------------------------------------------------------- ShimPump


class Recorder:
    def __init__(self) -> None:
        self.got: list[tuple[int, bytes, int]] = []  # (monotonic ns, payload, thread id)
        self.lock = threading.Lock()

    def put(self, payload: bytes) -> None:
        with self.lock:
            self.got.append((time.monotonic_ns(), payload, threading.get_ident()))

    def wait_for(self, n: int, timeout_s: float = 5.0) -> None:
        end = time.monotonic() + timeout_s
        while len(self.got) < n and time.monotonic() < end:
            time.sleep(0.005)


def test_pump_delays_every_message_and_is_never_early():
    rec = Recorder()
    pump = ShimPump(rec.put, LinkSettings(delay_ms=30), seed=0, name="test-delay")
    try:
        n = 100
        t_submit = []
        for i in range(n):
            t_submit.append(time.monotonic_ns())  # before submit: the pump's own "now" is later
            pump.submit(i.to_bytes(2, "big"))
            time.sleep(0.002)
        rec.wait_for(n)
        assert [p for _, p, _ in rec.got] == [i.to_bytes(2, "big") for i in range(n)]
        late = np.array([t - ts - 30 * MS for (t, _, _), ts in zip(rec.got, t_submit, strict=True)])
        assert late.min() >= 0  # none early
        # The pump thread publishes (submit() itself only when a message is already due as it
        # is called, i.e. the thread had not woken yet: possible on a loaded machine).
        assert any(tid != threading.get_ident() for _, _, tid in rec.got)
        assert len(pump.lateness_ns) > 0
        assert min(pump.lateness_ns) >= 0
        assert np.percentile(list(pump.lateness_ns), 50) < 5 * MS  # generous
        assert np.percentile(late, 50) < 5 * MS
        assert pump.counters()["delivered"] == n and pump.counters()["in_flight"] == 0
    finally:
        pump.close()


def test_pump_zero_delay_publishes_inline():
    rec = Recorder()
    pump = ShimPump(rec.put, LinkSettings(), seed=0, name="test-inline")
    try:
        for i in range(20):
            pump.submit(bytes([i]))
            assert len(rec.got) == i + 1 and rec.got[-1][1] == bytes([i])
        assert {tid for _, _, tid in rec.got} == {threading.get_ident()}
        assert len(pump.lateness_ns) == 0  # the thread never published
        c = pump.counters()
        assert (c["sent"], c["delivered"], c["in_flight"]) == (20, 20, 0)
    finally:
        pump.close()


def test_pump_due_at_once_publishes_inline_through_the_shim():
    # Not a pass-through link (delay 30 ms), but every message skips the delay (reorder = 1):
    # each is due when submitted, so submit() still publishes it before returning.
    rec = Recorder()
    pump = ShimPump(rec.put, LinkSettings(delay_ms=30, reorder=1.0), seed=0, name="test-due")
    try:
        for i in range(20):
            pump.submit(bytes([i]))
            assert len(rec.got) == i + 1 and rec.got[-1][1] == bytes([i])
        assert {tid for _, _, tid in rec.got} == {threading.get_ident()}
        assert pump.counters()["reordered"] == 20
    finally:
        pump.close()


def test_pump_set_settings_changes_later_messages():
    rec = Recorder()
    pump = ShimPump(rec.put, LinkSettings(delay_ms=300), seed=0, name="test-set")
    try:
        t_a = time.monotonic_ns()
        pump.submit(b"a")
        pump.set_settings(LinkSettings(delay_ms=20))
        assert pump.settings.delay_ms == 20
        t_b = time.monotonic_ns()
        pump.submit(b"b")
        rec.wait_for(2)
        assert [p for _, p, _ in rec.got] == [b"b", b"a"]  # b overtakes a
        got = {p: t for t, p, _ in rec.got}
        assert got[b"a"] - t_a >= 300 * MS
        assert got[b"b"] - t_b >= 20 * MS
        assert got[b"b"] - t_b < 250 * MS  # generous: it did not wait for a's 300 ms
        pump.set_settings(LinkSettings())
        pump.submit(b"c")
        assert rec.got[-1][1] == b"c"  # zero delay again: inline
    finally:
        pump.close()


def test_pump_close_stops_the_thread():
    rec = Recorder()
    name = "test-close"
    pump = ShimPump(rec.put, LinkSettings(delay_ms=10_000), seed=0, name=name)

    def alive():
        return [t for t in threading.enumerate() if t.name == f"ammt-{name}" and t.is_alive()]

    assert alive()
    pump.submit(b"far future")  # the thread now sleeps towards a release 10 s away
    time.sleep(0.02)
    t0 = time.monotonic()
    pump.close()
    assert time.monotonic() - t0 < 0.9  # woken, not timed out by join(1.0)
    assert not alive()
    time.sleep(0.05)
    assert rec.got == []


def test_pump_counts_put_errors_and_carries_on():
    calls: list[bytes] = []

    def put(p: bytes) -> None:
        calls.append(p)
        if p == b"boom":
            raise RuntimeError("session closed")

    pump = ShimPump(put, LinkSettings(), seed=0, name="test-err")
    try:
        pump.submit(b"boom")
        pump.submit(b"ok")
        assert calls == [b"boom", b"ok"] and pump.put_errors == 1
    finally:
        pump.close()


# --------------------------------------------------------------------------- parse_link_query


def test_parse_link_query_parameters():
    assert parse_link_query("delay_ms=100;jitter_ms=5", None) == {
        "delay_ms": 100.0,
        "jitter_ms": 5.0,
    }
    assert parse_link_query("delay_ms=100&loss=0.1", None) == {"delay_ms": 100.0, "loss": 0.1}
    assert parse_link_query("jitter_dist=pareto;jitter_ms=2", b"") == {
        "jitter_dist": "pareto",
        "jitter_ms": 2.0,
    }
    assert parse_link_query("", None) == {}
    changes = parse_link_query("delay_ms=100;jitter_ms=5", None)
    s = LinkSettings().replace(**changes)
    assert (s.delay_ms, s.jitter_ms) == (100.0, 5.0)


def test_parse_link_query_json_payload():
    body = json.dumps({"delay_ms": 80, "jitter_dist": "uniform", "loss": 0.2}).encode()
    assert parse_link_query("", body) == {"delay_ms": 80, "jitter_dist": "uniform", "loss": 0.2}
    # parameters are applied after the payload
    assert parse_link_query("delay_ms=10", body)["delay_ms"] == 10.0


@pytest.mark.parametrize(
    "params", ["delay_ms=abc", "delay_ms=", "loss=0.1;jitter_ms=5ms", "delay_ms"]
)
def test_parse_link_query_bad_number(params):
    with pytest.raises(ValueError, match="not a number"):
        parse_link_query(params, None)


@pytest.mark.parametrize("payload", [b"[1, 2]", b"5", b'"delay_ms"', b"null"])
def test_parse_link_query_non_object_json(payload):
    with pytest.raises(ValueError, match="JSON object"):
        parse_link_query("", payload)


@pytest.mark.parametrize("payload", [b"{delay_ms: 1}", b"\xff\xfe", b"{"])
def test_parse_link_query_not_json(payload):
    with pytest.raises(ValueError, match="not JSON"):
        parse_link_query("", payload)
