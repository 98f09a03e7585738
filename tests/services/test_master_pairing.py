"""The master's handshake retries (no network: the request is caught where it is sent)."""

from __future__ import annotations

import threading
from types import SimpleNamespace

from bridge.app import registry
from bridge.net.pairing import PairReply
from bridge.services import master as master_mod
from bridge.services.config import MasterServiceConfig
from bridge.services.master import MasterService


def test_each_retry_names_the_next_sequence_number_as_of_its_sending(monkeypatch, tmp_path):
    """While the slave does not answer, the master goes on numbering its messages; a
    retry that repeated the first request would name a number seconds old, and the slave
    would take the master's next messages for a jump far past it."""
    cfg = registry.load_config(
        MasterServiceConfig,
        None,
        {"transport": {"pair": "retry"}},
    )
    m = MasterService(cfg, lambda: None, out=tmp_path / "master")  # type: ignore[arg-type,return-value]
    named: list[int] = []

    def request_pairing(session, root, req, auth_request=None, auth_reply=None):
        named.append(req.next_seq)
        m.ctrl.seq += 1000  # a second of messages at 1 kHz before the next attempt
        return PairReply(True, 42, 1) if len(named) == 3 else None

    monkeypatch.setattr(master_mod, "request_pairing", request_pairing)
    monkeypatch.setattr(master_mod.time, "sleep", lambda s: None)
    ep = SimpleNamespace(session=None, keys=SimpleNamespace(root="ammt/retry"))
    assert m._pair(ep, 10.0, threading.Event())  # type: ignore[arg-type]
    assert named == [1, 1001, 2001]
    assert m.inbox.peer is not None and m.inbox.peer.peer_boot == 42
