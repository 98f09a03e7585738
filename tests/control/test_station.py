"""The per-side tick objects: send schedule, hold-on-silence, records, schema from fields."""

from __future__ import annotations

import dataclasses
import math

import pytest

from bridge.control.params import ControlParams, Scheme
from bridge.control.station import MasterStation, MasterTick, SlaveStation, SlaveTick
from bridge.control.tasks import NO_PHASE
from bridge.logs.session import TICKS, tick_schema
from bridge.wire.messages import MasterToSlave

P0 = (0.0, 0.0, 0.01)
V0 = (0.0, 0.0, 0.0)


def test_master_sends_every_nth_period_with_advancing_sequence():
    st = MasterStation(ControlParams(), 2.5e-4, send_every=4)
    sent = []
    for i in range(12):
        st.tick(i * 250_000, P0, V0, None)
        sent.append(st.sent)
    assert [m is not None for m in sent] == [True, False, False, False] * 3
    assert [m.seq for m in sent if m is not None] == [1, 2, 3]


def test_master_record_holds_inputs_and_outputs():
    st = MasterStation(ControlParams(), 1e-3)
    tk = st.tick(5_000_000, P0, V0, None, scale=0.5, phase=2, window=True)
    assert isinstance(tk, MasterTick)
    assert (tk.t_ns, tk.p_m, tk.v_m, tk.scale, tk.phase, tk.window) == (
        5_000_000,
        P0,
        V0,
        0.5,
        2,
        True,
    )
    assert (tk.taken_seq, tk.taken_boot) == (-1, -1)
    assert math.isnan(tk.jump) and tk.f_m == 0.0 and tk.mode == 0
    assert tk.row() == tuple(getattr(tk, f.name) for f in dataclasses.fields(tk))
    assert MasterStation(ControlParams(), 1e-3).tick(0, P0, V0, None).phase == NO_PHASE


def test_master_step_is_tick_without_the_record():
    a, b = MasterStation(ControlParams(), 1e-3), MasterStation(ControlParams(), 1e-3)
    for i in range(5):
        p = (0.0, 0.0, 0.01 - 1e-4 * i)
        e = a.step(i * 1_000_000, p, (0.0, 0.0, -0.1), None)
        tk = b.tick(i * 1_000_000, p, (0.0, 0.0, -0.1), None)
        assert e == tk.E_m and a.force == b.force
        # step + record is tick: the simulator's logged run records this way
        rec = a.record(MasterTick, i * 1_000_000, p, (0.0, 0.0, -0.1), None, e)
        assert repr(rec) == repr(tk)
        values = a.record(lambda *v: v, i * 1_000_000, p, (0.0, 0.0, -0.1), None, e)
        assert repr(values) == repr(rec.row())  # positionally, in the record's field order


def test_scale_reaches_the_device_force_and_the_energy():
    st = MasterStation(ControlParams(scheme=Scheme.DIRECT), 1e-3)
    st.ctrl.model.on_update(0.0, 0.0, 0.0, 2.0)  # direct reflection renders 2 N
    tk = st.tick(0, P0, (0.0, 0.0, 0.1), None, scale=0.25)
    assert tk.f_m == pytest.approx(2.0)
    assert st.force[2] == pytest.approx(2.0 * 0.25 * st.ctrl.n[2])
    assert tk.E_m == pytest.approx(-(2.0 * 0.25) * 0.1 * 1e-3)


def test_slave_holds_while_the_master_is_silent():
    st = SlaveStation(ControlParams(scheme=Scheme.MMT), 1 / 450)
    msg = MasterToSlave(1, 0, (0.0, 0.0, 0.005), V0, 0.0, False, 7)
    tk = st.tick(0, P0, 0.0, msg)
    assert not tk.holding and tk.x_sd == (0.0, 0.0, 0.005)  # tracks the master
    msg2 = MasterToSlave(2, 1, (0.0, 0.0, 0.0), V0, 0.0, False, 7)
    tk = st.tick(2_222_222, (0.0, 0.0, 0.009), 0.0, msg2, master_silent=True)
    assert tk.holding and st.holding
    assert tk.x_sd == (0.0, 0.0, 0.009)  # holds where the robot is, ignores the message
    assert (tk.taken_seq, tk.taken_boot) == (2, 7)
    assert isinstance(tk, SlaveTick) and st.sent is not None


def test_send_every_must_be_positive():
    with pytest.raises(ValueError):
        MasterStation(ControlParams(), 1e-3, send_every=0)
    with pytest.raises(ValueError):
        SlaveStation(ControlParams(), 1e-3, send_every=0)


def test_tick_schema_is_generated_from_the_record():
    for topic, cls in (("/master/tick", MasterTick), ("/slave/tick", SlaveTick)):
        names = [f.name for f in dataclasses.fields(cls)]
        assert [n for n, _ in TICKS[topic]] == names
        title, schema = tick_schema(topic)
        assert all(f'"title": "{n}"' in schema.decode() for n in names)


@pytest.mark.parametrize("scheme", list(Scheme))
def test_slave_step_is_tick_without_the_record(scheme):
    """Through free motion, contact, force control, release and a silence of the master:
    `step` commands, sends and leaves the controller exactly as `tick` does."""
    a = SlaveStation(ControlParams(scheme=scheme), 1 / 450)
    b = SlaveStation(ControlParams(scheme=scheme), 1 / 450)
    modes = set()
    for i in range(600):
        t = i * 2_222_222
        depth = max(0.0, min(i - 20, 420 - i) * 8e-5)  # into a 0.025 N/mm^2 object and out
        p_s = (0.0, 0.0, -depth)
        f_e = 2.5e4 * depth * depth + 1e-3 * math.sin(i)
        msg = MasterToSlave(i + 1, t, (0.0, 0.0, -1.1 * depth), V0, min(6.0, 0.03 * i), i > 50)
        taken = msg if i % 3 else None
        silent = 300 <= i < 320
        x_sd = a.step(t, p_s, f_e, taken, master_silent=silent)
        tk = b.tick(t, p_s, f_e, taken, master_silent=silent)
        assert x_sd == tk.x_sd and a.holding == b.holding == silent
        rec = a.record(SlaveTick, t, p_s, f_e, taken, x_sd, master_silent=silent)
        assert repr(rec) == repr(tk)
        assert (a.sent is None) == (b.sent is None)
        if a.sent is not None:
            assert b.sent is not None and a.sent.to_wire() == b.sent.to_wire()
        modes.add(int(a.ctrl.mode))
    assert a.ctrl.episode == b.ctrl.episode >= 1 and a.ctrl.segment == b.ctrl.segment > 0
    assert (a.ctrl.mode, a.ctrl.k, a.ctrl.f_e) == (b.ctrl.mode, b.ctrl.k, b.ctrl.f_e)
    if scheme is Scheme.ADAPTIVE:
        assert modes == {0, 1, 2, 3}  # free, hold, force control, release
