"""Simulated stand-ins: environments, robot, haptic device, force sensor, virtual subjects."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.control.tasks import PressTask
from devices.interfaces import ForceSensor, HapticDevice, Robot
from sim_backends.environments import (
    ENVIRONMENTS,
    HuntCrossley,
    LinearSpring,
    QuadraticObject,
    SiliconeBlock,
    make_environment,
)
from sim_backends.haptic import SimHapticDevice
from sim_backends.operator import SimOperator, Subject
from sim_backends.robot import SimRobot
from sim_backends.sensor import SimForceSensor

ENV_NAMES = ["linear", "quadratic", "hunt-crossley", "silicone"]
ZERO = (0.0, 0.0, 0.0)


def norm(v):
    return math.sqrt(sum(c * c for c in v))


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


# ------------------------------------------------------------------------------ environments


def test_environment_registry_has_the_four_objects():
    assert set(ENV_NAMES) <= set(ENVIRONMENTS)
    assert isinstance(make_environment("linear"), LinearSpring)
    assert isinstance(make_environment("quadratic"), QuadraticObject)
    assert isinstance(make_environment("hunt-crossley"), HuntCrossley)
    assert isinstance(make_environment("silicone"), SiliconeBlock)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_environment_zero_above_surface_and_outside_extent(name):
    env = make_environment(name, surface=0.01, extent=(-0.1, 0.1))
    for z in (0.011, 0.0100001, 0.01, 0.5):  # above and exactly at the surface
        for x in (-0.1, 0.0, 0.1):
            assert env.force((x, 0.0, z), ZERO) == ZERO
            assert env.force((x, 0.0, z), (0.0, 0.0, -0.05)) == ZERO
    for x in (-0.2, -0.1000001, 0.1000001, 0.3):  # below the surface but beside the box
        for z in (0.005, -0.01):
            assert env.force((x, 0.0, z), ZERO) == ZERO


@pytest.mark.parametrize("name", ENV_NAMES)
def test_environment_pushes_out_along_normal_below_surface(name):
    env = make_environment(name, surface=0.01, extent=(-0.1, 0.1))
    previous = 0.0
    for d in (1e-4, 1e-3, 5e-3, 1e-2, 2e-2):
        f = env.force((0.05, 0.3, 0.01 - d), ZERO)
        assert f[0] == 0.0 and f[1] == 0.0
        assert f[2] > previous  # positive along +n, stiffer the deeper
        previous = f[2]


@pytest.mark.parametrize("name", ENV_NAMES)
def test_environment_tilted_normal(name):
    n = (0.0, 0.6, 0.8)
    env = make_environment(name, surface=0.02, normal=n)
    d = 0.005
    p = (0.0, n[1] * (0.02 - d), n[2] * (0.02 - d))
    f = env.force(p, ZERO)
    mag = norm(f)
    assert mag > 0.0
    for i in range(3):
        assert f[i] == pytest.approx(mag * n[i], rel=1e-12, abs=1e-15)
    assert env.force((0.0, n[1] * 0.03, n[2] * 0.03), ZERO) == ZERO


def test_environment_laws():
    assert LinearSpring(k=300.0).force((0.0, 0.0, -0.013), ZERO)[2] == pytest.approx(3.9)
    d = math.sqrt(4.0 / 2.5e4)
    assert QuadraticObject().force((0.0, 0.0, -d), ZERO) == (0.0, 0.0, 4.0)
    assert QuadraticObject().k_e == 2.5e4  # eq. (36): 0.025 N/mm^2
    e_star = 25e3 / (1 - 0.25)
    expected = 4.0 / 3.0 * e_star * math.sqrt(0.01) * 0.01**1.5
    assert SiliconeBlock().force((0.0, 0.0, -0.01), ZERO)[2] == pytest.approx(expected)


@pytest.mark.parametrize("name", ["hunt-crossley", "silicone"])
def test_viscoelastic_contact_damps_and_never_pulls(name):
    env = make_environment(name)
    p = (0.0, 0.0, -0.005)
    static = env.force(p, ZERO)[2]
    pressing = env.force(p, (0.0, 0.0, -0.05))[2]  # moving into the object: d_dot > 0
    releasing = env.force(p, (0.0, 0.0, 0.05))[2]
    assert pressing > static > releasing > 0.0
    # withdrawing faster than 1/alpha would make the law negative: clamped to no force
    assert env.force(p, (0.0, 0.0, 10.0)) == ZERO


def test_make_environment_unknown_name_lists_choices():
    with pytest.raises(ValueError) as info:
        make_environment("nope")
    msg = str(info.value)
    assert "nope" in msg
    for name in ENV_NAMES:
        assert name in msg


def test_make_environment_passes_parameters():
    env = make_environment("linear", k=500.0, surface=0.002)
    assert env.force((0.0, 0.0, 0.0), ZERO)[2] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------ robot


def test_robot_follows_ramp_with_30ms_lag():
    dt = 1e-3
    v = 0.05  # m/s, below v_max
    robot = SimRobot(p0=ZERO)
    assert isinstance(robot, Robot)
    t = 0.0
    lags = []
    for i in range(1, 1001):
        t = i * dt
        robot.command((0.0, 0.0, -v * t))
        robot.advance(dt)
        if t > 0.5:  # transient over (17 time constants)
            # the time shift that maps the command ramp onto the robot position
            lags.append(t - (-robot.p[2] / v))
    lag = float(np.mean(lags))
    assert np.ptp(lags) < 1e-6  # a steady lag
    # first-order lag tau = 30 ms; one explicit Euler step reads dt less
    assert 0.027 <= lag <= 0.031
    assert robot.v[2] == pytest.approx(-v, rel=1e-6)


def test_robot_respects_speed_limit():
    dt = 1e-3
    robot = SimRobot(p0=ZERO, v_max=0.25)
    target = (0.3, 0.4, 0.0)  # 0.5 m away along (0.6, 0.8, 0)
    robot.command(target)
    prev = robot.p
    for i in range(1, 4001):
        robot.advance(dt)
        step = norm(tuple(a - b for a, b in zip(robot.p, prev, strict=True)))
        assert step <= 0.25 * dt * (1 + 1e-9)
        assert norm(robot.v) <= 0.25 * (1 + 1e-9)
        prev = robot.p
        if i == 1000:
            # saturated all the way so far: after 1 s at 0.25 m/s it has covered 0.25 m
            assert norm(robot.p) == pytest.approx(0.25, rel=1e-6)
            assert robot.p[0] / robot.p[1] == pytest.approx(0.75)  # straight to the target
    assert robot.p == pytest.approx(target, abs=1e-6)


def test_robot_hold_and_close():
    robot = SimRobot(p0=ZERO)
    robot.open()
    robot.command((0.0, 0.0, 0.1))
    for _ in range(10):
        robot.advance(1e-3)
    here = robot.p
    robot.hold()
    assert robot.cmd == here
    robot.command((0.0, 0.0, -1.0))
    robot.advance(1e-3)
    robot.close()
    assert not robot.is_open
    here = robot.p
    for _ in range(100):
        robot.advance(1e-3)
    assert robot.p == pytest.approx(here, abs=1e-12)


def test_robot_context_manager_holds_on_exception():
    with pytest.raises(RuntimeError):
        with SimRobot(p0=ZERO) as robot:
            assert robot.is_open
            robot.command((0.0, 0.0, 0.5))
            robot.advance(1e-3)
            raise RuntimeError("boom")
    assert not robot.is_open
    assert robot.cmd == robot.p


# ------------------------------------------------------------------------------ haptic device


def test_haptic_forces_only_when_enabled():
    dev = SimHapticDevice(p0=ZERO, mass=0.05, damping=0.5)
    assert isinstance(dev, HapticDevice)
    dev.set_force((0.0, 0.0, 2.0))
    for _ in range(100):
        dev.advance(1e-3, ZERO)
    assert dev.position() == ZERO
    assert dev.velocity() == ZERO
    dev.enable_force(True)
    dev.set_force((0.0, 0.0, 2.0))
    dev.advance(1e-3, ZERO)
    assert dev.velocity()[2] == pytest.approx(2.0 / 0.05 * 1e-3)
    assert dev.position()[2] > 0.0
    dev.enable_force(False)
    assert dev.f == ZERO
    v = dev.velocity()[2]
    dev.advance(1e-3, ZERO)
    assert dev.velocity()[2] < v  # only damping acts now


def test_haptic_hand_force_and_extra_mass():
    a = SimHapticDevice(p0=ZERO, mass=0.05, damping=0.0)
    b = SimHapticDevice(p0=ZERO, mass=0.05, damping=0.0)
    a.advance(1e-3, (1.0, 0.0, 0.0))
    b.advance(1e-3, (1.0, 0.0, 0.0), extra_mass=0.45)
    assert a.velocity()[0] == pytest.approx(10 * b.velocity()[0])


def test_haptic_close_disables_force():
    dev = SimHapticDevice(p0=ZERO)
    dev.open()
    dev.enable_force(True)
    dev.set_force((0.0, 0.0, 3.0))
    dev.close()
    assert not dev.is_open
    assert not dev.enabled
    assert dev.f == ZERO
    dev.advance(1e-3, ZERO)
    assert dev.position() == ZERO
    dev.close()  # safe twice


def test_haptic_context_manager_disables_on_exception():
    with pytest.raises(KeyError):
        with SimHapticDevice(p0=ZERO) as dev:
            assert dev.is_open
            dev.enable_force(True)
            dev.set_force((1.0, 1.0, 1.0))
            raise KeyError("boom")
    assert not dev.is_open and not dev.enabled
    assert dev.f == ZERO


HAND = st.floats(min_value=-0.2, max_value=0.2)
SPEED = st.floats(min_value=-2.0, max_value=2.0)
VEC = st.tuples(HAND, HAND, HAND)


@settings(max_examples=300, deadline=None)
@given(
    p=VEC,
    v=st.tuples(SPEED, SPEED, SPEED),
    p_hd=VEC,
    f=st.tuples(*[st.floats(min_value=-20.0, max_value=20.0)] * 3),
    enabled=st.booleans(),
    dt=st.sampled_from([250e-6, 1e-3, 37e-6]),
    seed=st.integers(0, 2**32 - 1),
)
def test_haptic_advance_held_is_advance_under_the_hand_force(p, v, p_hd, f, enabled, dt, seed):
    """The station's one-call step is the device's step under the operator's hand force,
    bit for bit (the simulator's results rest on it)."""
    subject = Subject.sample(np.random.default_rng(seed))
    op = SimOperator(subject, PressTask())
    op.p_hd = p_hd
    a, b = SimHapticDevice(p0=p), SimHapticDevice(p0=p)
    for dev in (a, b):
        dev.v = v
        dev.enable_force(enabled)
        dev.set_force(f)
    for _ in range(3):
        a.advance(dt, op.hand_force(a.p, a.v), subject.hand_mass)
        b.advance_held(dt, p_hd, subject.hand_stiffness, subject.hand_damping, subject.hand_mass)
        assert (a.p, a.v) == (b.p, b.v)
        assert [bits(c) for c in a.p + a.v] == [bits(c) for c in b.p + b.v]


# ------------------------------------------------------------------------------ force sensor


def test_sensor_bias_tares():
    bias = (0.3, -0.2, 0.5)
    s = SimForceSensor(np.random.default_rng(0), noise_std=0.0, bias=bias)
    assert isinstance(s, ForceSensor)
    s.measure(0, ZERO)
    assert s.read() == pytest.approx(bias)
    s.bias()
    assert s.read() == pytest.approx(ZERO, abs=1e-15)
    s.measure(1_000_000, (1.0, -2.0, 3.0))
    assert s.read() == pytest.approx((1.0, -2.0, 3.0), abs=1e-12)


def test_sensor_noise_std_matches_configuration():
    sigma = 0.01
    s = SimForceSensor(np.random.default_rng(42), noise_std=sigma)
    s.measure(0, ZERO)
    s.bias()
    samples = []
    for i in range(1, 20001):
        s.measure(i * 1_000_000, (0.0, 0.0, 1.0))
        samples.append(s.read())
    arr = np.array(samples)
    std = arr.std(axis=0)
    assert np.allclose(std, sigma, rtol=0.03)
    # tared with one noisy sample: the mean is within a few sigma of the true force
    assert np.allclose(arr.mean(axis=0), (0.0, 0.0, 1.0), atol=5 * sigma)


def test_sensor_noise_is_seeded():
    def readings(seed):
        s = SimForceSensor(np.random.default_rng(seed), noise_std=0.01)
        out = []
        for i in range(100):
            s.measure(i * 1_000_000, ZERO)
            out.append(s.read())
        return out

    assert readings(3) == readings(3)
    assert readings(3) != readings(4)


def test_sensor_noise_is_the_generators_blocks():
    """Each sample's noise is the next row of `standard_normal((4096, 3)) * noise_std` drawn
    from the sensor's generator, a block at a time (the simulator's results rest on it)."""
    sigma, bias = 0.01, (0.3, -0.2, 0.5)
    s = SimForceSensor(np.random.default_rng(11), noise_std=sigma, bias=bias)
    rng = np.random.default_rng(11)
    blocks = np.concatenate([rng.standard_normal((4096, 3)) * sigma for _ in range(2)])
    for i in range(5000):  # into the second block
        s.measure(i * 1_000_000, (0.0, 0.0, 1.5))
        n = blocks[i]
        assert s.sample == (0.0 + bias[0] + n[0], 0.0 + bias[1] + n[1], 1.5 + bias[2] + n[2])
        assert all(type(c) is float for c in s.sample)


def test_sensor_samples_and_holds_at_its_rate():
    s = SimForceSensor(np.random.default_rng(0), noise_std=0.01, rate_hz=500.0)
    period = 2_000_000
    held = {}
    for i in range(0, 81):  # 20 ms at 0.25 ms steps; the true force changes every call
        t = i * 250_000
        s.measure(t, (0.0, 0.0, float(i)))
        r, n = s.read_sample()
        assert r == s.read() and n == t // period + 1  # the number of the sample held
        held.setdefault(t // period, set()).add(r)
        if t % period == 0:  # a sample is taken now, from the force now
            assert r[2] == pytest.approx(i + 0.5, abs=0.06)
    assert len(held) == 11
    for readings in held.values():
        assert len(readings) == 1  # constant between samples
    assert len({next(iter(v)) for v in held.values()}) == 11


# --------------------------------------------------------------------------------- subjects


def test_subject_sample_is_seeded():
    a = Subject.sample(np.random.default_rng(1))
    b = Subject.sample(np.random.default_rng(1))
    c = Subject.sample(np.random.default_rng(2))
    assert a == b
    assert a != c
    base = Subject()
    names = [f.name for f in dataclasses.fields(Subject)]
    assert sum(getattr(a, n) != getattr(c, n) for n in names) >= len(names) - 1
    for s in (a, c):
        for n in names:
            mean = getattr(base, n)
            value = getattr(s, n)
            if n == "hold_s":
                assert value == mean  # the task's hold is not varied
            else:
                assert 0.75 * mean <= value <= 1.25 * mean


def test_subject_zero_spread_is_population_mean():
    assert Subject.sample(np.random.default_rng(7), spread=0.0) == Subject()
