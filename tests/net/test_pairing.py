"""Pairing and authentication: the peer filter's rules, the handshake records, the MAC."""

from __future__ import annotations

import hashlib
import hmac

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.net.pairing import QUIET_KINDS, PairReply, PairRequest, PeerFilter, params_digest
from bridge.wire.auth import (
    MAC_BYTES,
    Authenticator,
    PairKeyError,
    generate_key,
    hmac_states,
    load_key,
)
from bridge.wire.messages import WireError

MS = 1_000_000
KEY = bytes(range(32))


def paired(max_age_ms: float = 250.0) -> PeerFilter:
    f = PeerFilter(max_rate_hz=1000.0, max_age_ns=int(max_age_ms * MS))
    f.pair(boot=7, next_seq=100, now_ns=0)
    return f


def test_unpaired_filter_accepts_nothing():
    f = PeerFilter(1000.0, 250 * MS)
    assert f.check(7, 1, 0, 0) == "unpaired"


def test_only_the_paired_incarnation_is_accepted():
    f = paired()
    assert f.check(8, 100, 0, MS) == "foreign"
    assert f.check(7, 100, 0, MS) is None


def test_sequence_must_advance():
    f = paired()
    assert f.check(7, 100, 0, MS) is None
    assert f.check(7, 100, 0, 2 * MS) == "stale"  # a duplicate
    assert f.check(7, 99, 0, 2 * MS) == "before-pairing"  # in flight at the handshake
    assert f.check(7, 99, 0, 2000 * MS) == "stale"  # later: a replay (and old)
    assert f.check(7, 101, 2000 * MS, 2001 * MS) is None
    assert f.check(7, 99, -MS, 2002 * MS) == "stale"  # from before the newest by far


def test_a_huge_sequence_number_cannot_lock_the_peer_out():
    """The single-packet hijack: seq 2^63 - 1 with the real incarnation."""
    f = paired()
    assert f.check(7, 2**63 - 1, 0, MS) == "seq-jump"
    # the real peer carries on
    assert f.check(7, 100, 0, 2 * MS) is None
    assert f.check(7, 101, 0, 3 * MS) is None


def test_sequence_may_advance_as_fast_as_time_allows():
    f = paired()
    # 1 s of silence at up to 1 kHz: 2000 + slack numbers are plausible, 10^6 are not
    assert f.check(7, 100 + 1_000_000, 0, 1000 * MS) == "seq-jump"
    assert f.check(7, 100 + 1500, 0, 1000 * MS) is None


def test_a_request_that_waited_does_not_rewind_the_same_incarnation():
    """A stalled slave answers a queued re-pairing request of its own master: the request
    names the sequence number of when it was made. Taken as it stands, it would make
    messages already accepted acceptable again, and the master's messages of the stall
    a "seq-jump" (a fresh-clone run rejected one of 2597 this way)."""
    f = PeerFilter(max_rate_hz=4000.0, max_age_ns=0)
    f.pair(boot=7, next_seq=100, now_ns=0)
    for i in range(200):  # 1 kHz for 0.2 s
        assert f.check(7, 100 + i, i * MS, i * MS) is None
    # stalled 2.6 s; then the request made at 0.2 s (next seq 300) is answered
    f.pair(boot=7, next_seq=300, now_ns=2800 * MS)
    assert f.check(7, 250, 250 * MS, 2800 * MS) is not None  # taken before: not again
    # the master sent on through the stall: its newest message is accepted
    assert f.check(7, 2900, 2800 * MS, 2801 * MS) is None
    # a request newer than what was taken moves the sequence on as before
    f.pair(boot=7, next_seq=5000, now_ns=2802 * MS)
    assert f.check(7, 4000, 2802 * MS, 2803 * MS) is not None
    assert f.check(7, 5000, 2803 * MS, 2804 * MS) is None


def test_a_late_request_does_not_make_a_taken_message_acceptable_again():
    """A request naming a number below what was taken since (it waited): a replay of a
    message taken before, once the handshake's grace second is over, is still stale."""
    f = PeerFilter(max_rate_hz=4000.0, max_age_ns=0)
    f.pair(boot=7, next_seq=100, now_ns=0)
    for i in range(200):
        assert f.check(7, 100 + i, i * MS, i * MS) is None
    f.pair(boot=7, next_seq=250, now_ns=2000 * MS)
    assert f.check(7, 260, 260 * MS, 3500 * MS) == "stale"
    assert f.check(7, 300, 3499 * MS, 3501 * MS) is None


def test_a_new_incarnation_starts_at_the_number_its_request_names():
    f = PeerFilter(max_rate_hz=4000.0, max_age_ns=0)
    f.pair(boot=7, next_seq=100, now_ns=0)
    assert f.check(7, 4000, 0, 500 * MS) is None
    f.pair(boot=8, next_seq=3, now_ns=600 * MS)  # a restarted master numbers from 1
    assert f.check(8, 3, 600 * MS, 601 * MS) is None
    assert f.check(8, 3 + 10_000, 601 * MS, 602 * MS) == "seq-jump"


def test_a_message_that_waited_much_longer_than_the_fastest_is_silence():
    f = paired(max_age_ms=250.0)
    # clocks differ by an unknown offset: only the excess over the fastest delay counts
    offset = 123_456 * MS
    assert f.check(7, 100, -offset, 50 * MS) is None  # 50 ms + offset
    assert f.check(7, 101, 10 * MS - offset, 60 * MS + 200 * MS) is None  # 250 ms
    assert f.check(7, 102, 20 * MS - offset, 20 * MS + 50 * MS + 6000 * MS) == "old"
    assert f.check(7, 103, 6000 * MS - offset, 6000 * MS + 51 * MS) is None


def test_a_message_overtaken_by_jitter_is_dropped_apart_from_stale_ones():
    f = paired()
    assert f.check(7, 100, 100 * MS, 150 * MS) is None
    assert f.check(7, 102, 102 * MS, 151 * MS) is None  # 101 is late
    assert f.check(7, 101, 101 * MS, 158 * MS) == "overtaken"
    assert f.check(7, 102, 102 * MS, 159 * MS) == "stale"  # a duplicate is not reordering
    assert f.check(7, 50, -2000 * MS, 3000 * MS) == "stale"  # from long ago: a replay
    assert "overtaken" in QUIET_KINDS and "stale" not in QUIET_KINDS


def test_pairing_again_with_the_same_incarnation_keeps_the_age_reference():
    """The master re-pairs every 100 ms while its slave is silent: a queue that built up
    meanwhile must not become the reference the next messages are aged against."""
    f = paired(max_age_ms=250.0)
    assert f.check(7, 100, 0, 50 * MS) is None  # 50 ms: the pair's fastest
    f.pair(7, 200, 3000 * MS)  # the same incarnation again, after an outage
    assert f.check(7, 200, 1000 * MS, 3000 * MS) == "old"  # waited 2 s in a queue
    f.pair(8, 1, 4000 * MS)  # a new incarnation: a new reference
    assert f.check(8, 1, 2000 * MS, 4000 * MS) is None


def test_the_age_reference_allows_two_clocks_drifting_apart():
    """200 ppm of creep: an hour at 50 ppm (180 ms) is not an outage; a queue is."""
    f = paired(max_age_ms=100.0)
    hour = 3_600_000 * MS
    assert f.check(7, 100, 0, 50 * MS) is None
    # an hour later the peer's clock is 180 ms behind: the delay reads 230 ms
    assert f.check(7, 200, hour, hour + 230 * MS) is None
    assert f.check(7, 201, hour + MS, hour + MS + 1230 * MS) == "old"


@given(st.lists(st.tuples(st.integers(-5, 10**6), st.integers(0, 10**9)), max_size=50))
def test_accepted_sequence_numbers_strictly_increase(msgs):
    f = paired(max_age_ms=0)
    last = 99
    now = 0
    for dseq, dt in msgs:
        now += dt
        if f.check(7, last + dseq, 0, now) is None:
            assert last + dseq > last
            last = last + dseq


def test_pair_records_round_trip_and_validate():
    req = PairRequest(2**62, "adaptive", params_digest("{}"), 5)
    assert PairRequest.from_wire(req.to_wire()) == req
    rep = PairReply(True, 9, 11, "")
    assert PairReply.from_wire(rep.to_wire()) == rep
    for bad in (b"", b"\x93\x01\x02\x03", PairReply(False, 1, 2, "x").to_wire()):
        with pytest.raises(WireError):
            PairRequest.from_wire(bad)
    with pytest.raises(WireError):
        PairRequest.from_wire(PairRequest(-1 % 2**63, "a", "b", 0).to_wire()[:-1])


def test_mac_round_trip_and_per_direction_context():
    m2s = Authenticator(KEY, "demo", "m2s")
    s2m = Authenticator(KEY, "demo", "s2m")
    other_pair = Authenticator(KEY, "lab2", "m2s")
    signed = m2s.sign(b"payload")
    assert len(signed) == len(b"payload") + MAC_BYTES
    assert m2s.verify(signed) == b"payload"
    for wrong in (s2m, other_pair, Authenticator(bytes(32), "demo", "m2s")):
        with pytest.raises(WireError) as e:
            wrong.verify(signed)
        assert e.value.kind == "mac"
    tampered = bytearray(signed)
    tampered[0] ^= 1
    with pytest.raises(WireError):
        m2s.verify(bytes(tampered))
    with pytest.raises(WireError):
        m2s.verify(b"short")


@pytest.mark.parametrize(
    ("key", "data", "expected"),
    [  # RFC 4231, test cases 1, 2 and 4 (keys of one block or less)
        (
            b"\x0b" * 20,
            b"Hi There",
            "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7",
        ),
        (
            b"Jefe",
            b"what do ya want for nothing?",
            "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843",
        ),
        (
            bytes(range(1, 26)),
            b"\xcd" * 50,
            "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b",
        ),
    ],
)
def test_the_hmac_states_give_rfc_4231s_hmac_sha256(key, data, expected):
    inner, outer = hmac_states(key)
    inner.update(data)
    outer.update(inner.digest())
    assert outer.hexdigest() == expected


@given(st.binary(min_size=32, max_size=32), st.text(max_size=40), st.binary(max_size=300))
def test_the_mac_is_hmac_sha256_of_the_context_and_payload_truncated(key, pair, payload):
    for direction in ("m2s", "pair-reply"):
        a = Authenticator(key, pair, direction)
        expected = hmac.new(key, a.context + payload, hashlib.sha256).digest()[:MAC_BYTES]
        assert a.mac(payload) == expected
        assert a.mac(payload) == expected  # the per-key states are copied, never used up


def test_key_files(tmp_path):
    p = generate_key(tmp_path / "pair.key")
    assert len(load_key(p)) == 32
    assert (p.stat().st_mode & 0o077) == 0
    (tmp_path / "bad.key").write_text("nothex")
    for bad in (tmp_path / "bad.key", tmp_path / "missing.key"):
        with pytest.raises(PairKeyError):
            load_key(bad)
    (tmp_path / "short.key").write_text("ab" * 8)
    with pytest.raises(PairKeyError, match="32 bytes"):
        load_key(tmp_path / "short.key")
