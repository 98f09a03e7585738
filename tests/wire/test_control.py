"""bridge.wire.control: sealed status and link requests and replies of a keyed pair."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.wire.control import WINDOW_NS, ControlAuth, Nonces
from bridge.wire.messages import WireError

KEY, OTHER = bytes(range(32)), bytes(range(1, 33))
NOW = 1_800_000_000_000_000_000


def kind(f) -> str:
    with pytest.raises(WireError) as e:
        f()
    return e.value.kind


def test_a_sealed_request_opens_once_and_its_reply_only_for_it():
    tool, service = ControlAuth(KEY, "p"), ControlAuth(KEY, "p")
    sealed, nonce = tool.request("link", b'{"loss": 1.0}', NOW)
    req = service.open_request("link", sealed, NOW + 10**9)
    assert req.body == b'{"loss": 1.0}' and req.nonce == nonce
    assert kind(lambda: service.open_request("link", sealed, NOW + 2 * 10**9)) == "replay"
    reply = service.reply("link", nonce, b'{"loss": 0.0}')
    assert tool.open_reply("link", nonce, reply) == b'{"loss": 0.0}'
    _, other_nonce = tool.request("link", b"", NOW)
    assert kind(lambda: tool.open_reply("link", other_nonce, reply)) == "replay"


def test_what_an_outsider_can_send_is_refused():
    service = ControlAuth(KEY, "p")
    outsider, other_pair = ControlAuth(OTHER, "p"), ControlAuth(KEY, "q")
    assert kind(lambda: service.open_request("status", b"", NOW)) == "mac"
    assert kind(lambda: service.open_request("status", b"x" * 40, NOW)) == "mac"
    assert (
        kind(lambda: service.open_request("link", outsider.request("link", b"", NOW)[0], NOW))
        == "mac"
    )
    assert (
        kind(lambda: service.open_request("link", other_pair.request("link", b"", NOW)[0], NOW))
        == "mac"
    )
    # a status request is not a link request, nor a request a reply
    status_req = ControlAuth(KEY, "p").request("status", b"", NOW)[0]
    assert kind(lambda: service.open_request("link", status_req, NOW)) == "mac"
    reply = service.reply("status", b"n" * 16, b"{}")
    assert kind(lambda: service.open_request("status", reply, NOW)) == "mac"
    # a reply not made with the key
    tool = ControlAuth(KEY, "p")
    _, nonce = tool.request("status", b"", NOW)
    assert (
        kind(lambda: tool.open_reply("status", nonce, outsider.reply("status", nonce, b"{}")))
        == "mac"
    )


@pytest.mark.parametrize("skew_s", [-31.0, 31.0])
def test_a_request_outside_the_window_is_refused(skew_s):
    sealed, _ = ControlAuth(KEY, "p").request("status", b"", NOW)
    late = NOW + int(skew_s * 1e9)
    assert kind(lambda: ControlAuth(KEY, "p").open_request("status", sealed, late)) == "window"
    # a host whose clock is 3.7 s off is well inside it
    assert ControlAuth(KEY, "p").open_request("status", sealed, NOW + 3_700_000_000).body == b""


@given(st.integers(0, 200), st.integers(1, 255))
def test_any_flipped_byte_of_a_sealed_request_is_refused(i, flip):
    sealed, _ = ControlAuth(KEY, "p").request("link", b'{"delay_ms": 5.0}', NOW)
    bad = bytearray(sealed)
    bad[i % len(bad)] ^= flip
    assert kind(lambda: ControlAuth(KEY, "p").open_request("link", bytes(bad), NOW)) == "mac"


def test_nonces_are_remembered_for_the_window_and_bounded():
    n = Nonces(window_ns=WINDOW_NS, kept=100)
    assert n.take(b"a", NOW) and not n.take(b"a", NOW + 1)
    assert n.take(b"a", NOW + 3 * WINDOW_NS)  # forgotten once outside any window
    for i in range(1000):
        n.take(i.to_bytes(16, "big"), NOW + 3 * WINDOW_NS)
    assert len(n._seen) <= 100
