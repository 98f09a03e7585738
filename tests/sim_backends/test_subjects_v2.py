"""Virtual subjects v2 (issue 12): population, motor noise, tremor, coupled hand, friction.

The behaviours are measured on the operator itself (its hand force at a held handle) where
that isolates them, and on short simulated runs where the loop matters.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.control.tasks import Phase, PressTask, SlideTask
from bridge.sim import SimConfig, simulate
from bridge.wire.units import MM
from sim_backends.drivers import SimHapticStation, draw_subject
from sim_backends.environments import ENVIRONMENTS, make_environment
from sim_backends.operator import (
    V2_RANGES,
    SimOperatorV2,
    SubjectV2,
)
from sim_backends.operators import OPERATORS

PLAN_DT = 1e-3


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32))
def test_sampling_is_deterministic_and_inside_the_documented_ranges(seed):
    a = SubjectV2.sample(np.random.default_rng(seed))
    b = SubjectV2.sample(np.random.default_rng(seed))
    assert a == b
    for name, (lo, hi) in V2_RANGES.items():
        v = getattr(a, name)
        if name == "hand_angle_deg":
            v = abs(v)
        assert lo <= v <= hi, name
    assert a.hold_s == 5.0


def test_population_varies_and_mirrors_the_angle():
    subjects = [SubjectV2.sample(np.random.default_rng(s)) for s in range(40)]
    assert len({s.noise_seed for s in subjects}) == 40
    assert any(s.hand_angle_deg < 0 for s in subjects)
    assert any(s.hand_angle_deg > 0 for s in subjects)
    # the simulator's draw for a seed is draw_subject's
    r = simulate(SimConfig(operator="v2", seed=5, duration_s=0.01))
    assert r.subject == draw_subject(5, operator="v2")
    assert isinstance(r.subject, SubjectV2)


@pytest.mark.parametrize(
    "bad",
    [
        {"motor_cv": -0.1},
        {"k_ratio": 0.5},
        {"hand_angle_deg": 120.0},
        {"tremor_hz": float("nan")},
        {"noise_seed": 1.5},
        {"proprio_delay": True},
    ],
)
def test_subject_v2_refuses_bad_values(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        SubjectV2(**bad)


def test_operator_params_and_overrides_are_checked():
    with pytest.raises(ValueError, match="unknown key.*'loud'.*allowed: visual"):
        SimConfig(operator="v2", operator_params={"loud": True})
    with pytest.raises(ValueError, match="true or false"):
        SimConfig(operator="v2", operator_params={"tremor": 1})
    with pytest.raises(ValueError, match="unknown key"):
        SimConfig(operator="v1", operator_params={"tremor": False})
    # v1's field names are not v2's, and the other way round
    with pytest.raises(ValueError, match="hand_stiffness"):
        SimConfig(operator="v2", subject_overrides={"hand_stiffness": 300.0})
    with pytest.raises(ValueError, match="motor_cv"):
        SimConfig(operator="v1", subject_overrides={"motor_cv": 0.02})
    with pytest.raises(ValueError, match="not a SubjectV2"):
        SimConfig(operator="v2", subject=OPERATORS["v1"].subject_type())
    r = simulate(
        SimConfig(operator="v2", seed=2, duration_s=0.01, subject_overrides={"motor_cv": 0.0})
    )
    assert r.subject == dataclasses.replace(draw_subject(2, operator="v2"), motor_cv=0.0)


def _holding(op: SimOperatorV2) -> SimOperatorV2:
    """`op` put in the hold phase for good (with felt_gain 0 its intent then stays)."""
    op.phase = Phase.HOLD
    op.hold_until_ns = op.settle_until_ns = 2**62
    return op


def _held_force(subject: SubjectV2, n: int, **params) -> np.ndarray:
    """The hand's force on a handle held still at the origin, the operator's intent set
    below it for 4 N into it and kept there (felt_gain 0), one sample per plan step."""
    subject = dataclasses.replace(subject, felt_gain=0.0)
    op = _holding(SimOperatorV2(subject, PressTask(), PLAN_DT, **params))
    k_xx, k_xz, k_zz, _ = subject.stiffness()
    # the intent offset (dx, dz) with no lateral and a -4 N normal elastic force
    det = k_xx * k_zz - k_xz * k_xz
    op.p_hd = ((k_xz * 4.0) / det, 0.0, (-k_xx * 4.0) / det)
    p = (0.0, 0.0, 0.0)
    out = np.empty((n, 3))
    for i in range(n):
        op.plan(i * 1_000_000, p, 4.0, 4.0)
        out[i] = op.hand_force(p, (0.0, 0.0, 0.0))
    return out


@pytest.mark.parametrize("cv", [0.01, 0.03])
def test_motor_noise_cv_of_a_held_force_is_the_drawn_cv(cv):
    s = dataclasses.replace(SubjectV2.sample(np.random.default_rng(11)), motor_cv=cv)
    fz = _held_force(s, 40_000, tremor=False)[2000:, 2]
    assert float(np.mean(fz)) == pytest.approx(-4.0, rel=0.01)
    assert float(np.std(fz) / -np.mean(fz)) == pytest.approx(cv, rel=0.2)
    # without noise, the held force is constant
    quiet = _held_force(s, 500, tremor=False, motor_noise=False)[:, 2]
    assert np.ptp(quiet) < 1e-12


@pytest.mark.parametrize("f_tr", [8.3, 11.6])
def test_tremor_spectrum_peaks_inside_8_to_12_hz(f_tr):
    s = dataclasses.replace(SubjectV2(noise_seed=4), tremor_hz=f_tr)
    fz = _held_force(s, 2**15, motor_noise=False)[1000:, 2]
    fz = fz - fz.mean()
    spec = np.abs(np.fft.rfft(fz * np.hanning(len(fz)))) ** 2
    freq = np.fft.rfftfreq(len(fz), PLAN_DT)
    # smooth over 1 Hz, then the peak
    w = max(1, int(1.0 / (freq[1] - freq[0])))
    smooth = np.convolve(spec, np.ones(w) / w, mode="same")
    peak = float(freq[int(np.argmax(smooth))])
    assert 8.0 <= peak <= 12.0
    assert peak == pytest.approx(f_tr, abs=0.6)


def test_free_hand_tremor_has_the_drawn_amplitude():
    """The tremor drive is scaled so that the free hand on the device moves tremor_amp."""
    s = SubjectV2(tremor_amp=50e-6, motor_cv=0.0, felt_gain=0.0, noise_seed=9)
    st_ = SimHapticStation("press", s, "v2")
    _holding(st_.operator)
    st_.open()
    n = 40_000  # 10 s at 4 kHz
    z = np.empty(n)
    for i in range(n):
        st_.poll(i * 250_000)
        z[i] = st_.device.p[2]
    z = z[4000:] - PressTask.start[2]
    assert float(np.std(z)) == pytest.approx(50e-6, rel=0.3)


def _stiff_wall_press(subject: SubjectV2, slide: bool, n_s: float = 4.5) -> np.ndarray:
    """The station's hand pressing a stiff local wall at z = 0 (the device renders
    3000 N/m below it, standing in for an ideal slave and a perfect model), with the
    operator's display showing the same force, for n_s seconds (the operator still in
    the task). Returns the normal force per ms."""
    task = "slide" if slide else "press"
    st_ = SimHapticStation(task, subject, "v2", {"motor_noise": False, "tremor": False})
    st_.open()
    st_.enable_force(True)
    out = []
    for i in range(int(n_s * 4000)):
        st_.poll(i * 250_000)
        z = st_.device.p[2]
        f = max(0.0, -3000.0 * z)
        st_.set_force((0.0, 0.0, f))
        if i % 4 == 0:
            st_.show(f)
            out.append(f)
    assert st_.phase is (Phase.SLIDE if slide else Phase.HOLD)
    return np.array(out)


def test_a_lateral_slide_changes_the_normal_force_only_with_cross_terms():
    """The slide starts about 1 s into the hold (3 s in); the runs end 1.5 s into it."""
    base = dataclasses.replace(SubjectV2(noise_seed=1), v_slide=60 * MM)
    coupled = dataclasses.replace(base, hand_angle_deg=45.0)
    uncoupled = dataclasses.replace(base, hand_angle_deg=0.0)
    # without cross terms the slide's normal force is the hold's (the press task's), to
    # the bit
    a, b = _stiff_wall_press(uncoupled, True), _stiff_wall_press(uncoupled, False)
    np.testing.assert_array_equal(a, b)
    # with them the slide changes it (the hand lags its intent: through the cross terms
    # that lag presses or lifts), beyond rounding
    c, d = _stiff_wall_press(coupled, True), _stiff_wall_press(coupled, False)
    assert c.max() > 3.0  # it pressed
    assert float(np.max(np.abs(c - d))) > 0.05


@settings(max_examples=40, deadline=None)
@given(
    name=st.sampled_from(sorted(ENVIRONMENTS)),
    mu=st.floats(0.05, 1.0),
    vx=st.floats(-0.2, 0.2).filter(lambda v: abs(v) > 2e-3),
    vy=st.floats(-0.2, 0.2),
    depth=st.floats(1 * MM, 15 * MM),
)
def test_friction_is_mu_fn_against_the_tangential_motion(name, mu, vx, vy, depth):
    env = make_environment(name, mu=mu)
    plain = make_environment(name)
    p, v = (0.0, 0.0, -depth), (vx, vy, 0.0)
    fx, fy, fz = env.force(p, v)
    assert fz == plain.force(p, v)[2]  # the normal force is unchanged
    speed = float(np.hypot(vx, vy))
    assert float(np.hypot(fx, fy)) == pytest.approx(mu * fz, rel=1e-12)
    assert fx * vx + fy * vy < 0.0  # opposing
    assert fx * vy - fy * vx == pytest.approx(0.0, abs=1e-12 * mu * fz * speed)  # collinear


def test_friction_is_linear_near_rest_and_absent_without_contact():
    env = make_environment("linear", mu=0.5, v_slip=1e-3)
    f_n = env.force((0.0, 0.0, -0.01), (0.0, 0.0, 0.0))[2]
    fx = env.force((0.0, 0.0, -0.01), (0.5e-3, 0.0, 0.0))[0]
    assert fx == pytest.approx(-0.5 * f_n * 0.5)  # half the slip speed: half the force
    assert env.force((0.0, 0.0, 0.01), (0.1, 0.0, 0.0)) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="mu"):
        make_environment("linear", mu=-0.1)


@pytest.mark.parametrize("task", ["press", "slide"])
def test_v2_runs_complete_the_task_and_are_deterministic(task):
    cfg = SimConfig(task=task, operator="v2", slave="ideal", delay_ms=25.0, seed=7)
    if task == "slide":
        cfg = dataclasses.replace(cfg, subject_overrides={"v_slide": 60 * MM}, duration_s=12.0)
    a = simulate(cfg)
    assert a.metrics.task_completed and a.metrics.stable
    w = a.series["window"] > 0
    assert abs(float(np.median(a.series["f_e"][w])) - 4.0) < 0.4
    if task == "press":
        b = simulate(cfg)
        for k in a.series:
            np.testing.assert_array_equal(a.series[k], b.series[k], err_msg=k)
    else:
        assert a.series["x_m_tan"].max() >= SlideTask.slide_to


def test_toml_subject_table_sets_v2_fields(tmp_path):
    from bridge.app.cli.sim import sim_config
    from bridge.wire.config import ConfigError

    p = tmp_path / "sim.toml"
    p.write_text('[sim]\noperator = "v2"\n[subject]\nmotor_cv = 0.015\ntremor_hz = 9.0\n')
    cfg = sim_config(argparse.Namespace(config=str(p)), {})
    assert cfg.subject_overrides == {"motor_cv": 0.015, "tremor_hz": 9.0}
    p.write_text('[sim]\noperator = "v2"\n[subject]\nhand_stiffness = 400.0\n')
    with pytest.raises(ConfigError, match="hand_stiffness"):
        sim_config(argparse.Namespace(config=str(p)), {})
    p.write_text('[sim]\noperator = "v2"\n[subject]\nmotor_cv = 0.9\n')
    with pytest.raises(ConfigError, match="motor_cv"):
        sim_config(argparse.Namespace(config=str(p)), {})
