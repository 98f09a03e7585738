"""ForceDimensionDevice against a fake Force Dimension SDK, no hardware needed.

The fake is tests/fakes/libdrd.c, compiled with gcc at test time into an FDSDK-style folder
(tests/fakes/build.py). forcedimension-core loads libdrd once per process, when it is first
imported, and keeps it: so the in-process tests set FDSDK before that import (the `fake`
fixture, once per module) and check that the library the package loaded is the fake; they
reset the fake's state before each test and drive it through its fake_* functions on the
same dlopen handle. What needs a different library, or none, runs in a fresh subprocess:
missing SDK, too old an SDK, package not installed, and a plain end-to-end open.

Skipped with the reason when gcc or forcedimension-core is missing (the latter is also why
nothing here imports forcedimension_core at module level); the tests that need neither (bad
arguments, package not installed) run anyway.
"""

from __future__ import annotations

import ctypes
import importlib.util
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from devices import forcedimension as fdmod
from devices.forcedimension import RATED_FORCE_N, ForceDimensionDevice
from devices.interfaces import DeviceError

REPO = Path(__file__).resolve().parents[2]
FAKES = Path(__file__).resolve().parent / "fakes"

DHD_ERROR_COM = 2
DHD_ERROR_NO_DEVICE_FOUND = 5
DHD_ERROR_TIMEOUT = 7
DHD_DEVICE_CUSTOM = 91


def _load(name: str):
    """tests/fakes/<name>.py by path (tests/ is not a package; no import-mode surprises)."""
    spec = importlib.util.spec_from_file_location(f"_ammt_fakes_{name}", FAKES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


build = _load("build")
gen_symbols = _load("gen_symbols")


def _have_fdc() -> bool:
    try:
        return importlib.util.find_spec("forcedimension_core") is not None
    except (ImportError, ValueError):
        return False


HAVE_FDC = _have_fdc()
NO_FDC = "forcedimension-core not installed (pip install 'ammt[forcedimension]', Python < 3.13)"
needs_fdc = pytest.mark.skipif(not HAVE_FDC, reason=NO_FDC)
no_system_sdk = pytest.mark.skipif(
    bool(build.system_libdrd()),
    reason="a libdrd in /usr/local/lib, which forcedimension-core always searches",
)


class FakeSDK:
    """The fake's test controls, on the library handle forcedimension-core loaded."""

    def __init__(self, path: Path) -> None:
        self.path = path
        lib = self.lib = ctypes.CDLL(str(path))
        d3 = ctypes.POINTER(ctypes.c_double)
        for name, args, res in [
            ("fake_reset", [], None),
            ("fake_set_devices", [ctypes.c_int], None),
            ("fake_set_serial", [ctypes.c_int, ctypes.c_int], None),
            ("fake_set_type", [ctypes.c_int, ctypes.c_int], None),
            ("fake_set_open_forces", [ctypes.c_int], None),
            ("fake_set_position", [ctypes.c_double] * 3, None),
            ("fake_set_velocity", [ctypes.c_double] * 3, None),
            ("fake_set_buttons", [ctypes.c_uint], None),
            ("fake_get_force", [d3], None),
            ("fake_get_commanded_force", [d3], None),
            ("fake_force_enabled", [], ctypes.c_int),
            ("fake_gravity_compensation", [], ctypes.c_int),
            ("fake_get_max_force", [], ctypes.c_double),
            ("fake_is_open", [], ctypes.c_int),
            ("fake_open_count", [], ctypes.c_int),
            ("fake_fail_next", [ctypes.c_int], None),
            ("fake_fail_on", [ctypes.c_char_p, ctypes.c_int, ctypes.c_int], None),
            ("fake_trace", [], ctypes.c_char_p),
            ("fake_trace_clear", [], None),
        ]:
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, res

    def __getattr__(self, name: str):
        return getattr(self.lib, f"fake_{name}")

    def _vec(self, fn) -> tuple[float, float, float]:
        out = (ctypes.c_double * 3)()
        fn(out)
        return (out[0], out[1], out[2])

    def force(self) -> tuple[float, float, float]:
        """What the device applies to the hand (zero while forces are disabled)."""
        return self._vec(self.lib.fake_get_force)

    def commanded(self) -> tuple[float, float, float]:
        return self._vec(self.lib.fake_get_commanded_force)

    def fail_on(self, fn: str, code: int, times: int = 1) -> None:
        self.lib.fake_fail_on(fn.encode(), code, times)

    def calls(self) -> list[str]:
        return self.lib.fake_trace().decode().split()


@pytest.fixture(scope="module")
def sdk_root(tmp_path_factory) -> Path:
    if build.gcc() is None:
        pytest.skip("gcc not found: the fake libdrd is compiled at test time")
    root = tmp_path_factory.mktemp("fdsdk")
    build.build_fake_sdk(root)
    return root


@pytest.fixture(scope="module")
def fake(sdk_root: Path) -> FakeSDK:
    """forcedimension-core imported in this process with FDSDK at the fake (see docstring)."""
    if not HAVE_FDC:
        pytest.skip(NO_FDC)
    lib_path = next(build.lib_dir(sdk_root).glob("libdrd.so.*")).resolve()
    already = sys.modules.get("forcedimension_core.runtime")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FDSDK", str(sdk_root))
        mp.delenv("FORCEDIM_SDK", raising=False)
        fdmod._load_sdk()
    from forcedimension_core import runtime

    loaded = Path(runtime._libdrd._name).resolve()
    if loaded != lib_path:
        pytest.skip(
            f"forcedimension_core was imported in this process before the fake "
            f"(from {loaded}; already imported: {already is not None})"
        )
    sdk = FakeSDK(lib_path)
    assert sdk.lib._handle == runtime._libdrd._handle, "not the library the package loaded"
    return sdk


@pytest.fixture
def sdk(fake: FakeSDK) -> FakeSDK:
    fake.reset()
    return fake


@pytest.fixture
def dev(sdk: FakeSDK):
    d = ForceDimensionDevice()
    d.open()
    sdk.trace_clear()
    yield d
    sdk.fail_next(0)  # cancel what a test left armed
    sdk.fail_on("", 0, 0)
    d.close()


def norm(v) -> float:
    return math.sqrt(sum(c * c for c in v))


# ------------------------------------------------------------------ the fake itself


def test_fake_defines_and_exports_every_symbol_the_package_declares(sdk: FakeSDK):
    decls = gen_symbols.declared_symbols()
    assert len(decls) > 200  # the parser found the package's declarations at all
    assert gen_symbols.check_source(decls, gen_symbols.c_prototypes()) == []
    assert gen_symbols.check_library(decls, sdk.path) == []


@needs_fdc
def test_symbol_check_catches_a_missing_symbol_and_a_wrong_return_type():
    decls = gen_symbols.declared_symbols()
    src = gen_symbols.C_SOURCE.read_text()
    src = src.replace("FDAPI double dhdGetMaxForce(", "FDAPI int dhdGetMaxForce(")
    src = "\n".join(ln for ln in src.splitlines() if not ln.startswith("FDAPI int drdStop("))
    problems = gen_symbols.check_source(decls, gen_symbols.c_prototypes(src))
    assert any(p.startswith("dhdGetMaxForce: returns int") for p in problems), problems
    assert any(p.startswith("drdStop: not defined") for p in problems), problems


# ------------------------------------------------------------------ open


def test_open_reports_the_device_and_leaves_forces_off(sdk: FakeSDK):
    assert sdk.force_enabled() == 0
    sdk.set_open_forces(1)  # the fake comes up with forces on: the driver must turn them off
    with ForceDimensionDevice() as d:
        assert d.is_open and sdk.is_open() == 1
        assert d.type_name == "delta.3"
        assert d.device_type is not None and d.device_type.name == "DELTA3"
        assert d.serial_number == 10001
        assert sdk.force_enabled() == 0 and not d.forces_enabled
        assert sdk.gravity_compensation() == 1
        assert d.force_limit_N == RATED_FORCE_N["DELTA3"] == 20.0
        assert sdk.get_max_force() == 20.0  # the SDK's own limit is set too
        assert "dhdEnableForce(1)" not in sdk.calls()


def test_gravity_compensation_can_be_turned_off(sdk: FakeSDK):
    with ForceDimensionDevice(gravity_compensation=False):
        assert sdk.gravity_compensation() == 0


def test_no_device_is_one_clear_error(sdk: FakeSDK):
    sdk.set_devices(0)
    d = ForceDimensionDevice()
    with pytest.raises(DeviceError, match=r"^no Force Dimension device found$"):
        d.open()
    assert not d.is_open and sdk.open_count() == 0


def test_open_by_serial(sdk: FakeSDK):
    sdk.set_devices(2)
    sdk.set_serial(1, 4242)
    with ForceDimensionDevice(serial=4242) as d:
        assert d.serial_number == 4242 and d.device_id == 1
    with pytest.raises(
        DeviceError,
        match=r"no Force Dimension device found with serial 999 "
        r"\(2 connected\)",
    ):
        ForceDimensionDevice(serial=999).open()


def test_a_failure_while_configuring_closes_the_device(sdk: FakeSDK):
    sdk.fail_on("dhdSetGravityCompensation", DHD_ERROR_COM)
    d = ForceDimensionDevice()
    with pytest.raises(DeviceError, match="set gravity compensation failed: communication"):
        d.open()
    assert not d.is_open and sdk.open_count() == 0 and sdk.force_enabled() == 0


def test_an_unknown_device_type_gets_the_conservative_limit(sdk: FakeSDK):
    sdk.set_type(0, DHD_DEVICE_CUSTOM)  # in DeviceType, not in RATED_FORCE_N
    with ForceDimensionDevice() as d:
        assert d.device_type.name == "CUSTOM"
        assert d.force_limit_N == fdmod.FALLBACK_FORCE_N == min(RATED_FORCE_N.values())
    sdk.set_type(0, 200)  # not even in DeviceType
    with ForceDimensionDevice(force_limit_N=3.0) as d:
        assert d.device_type is None and d.type_name == "unknown device"
        assert d.force_limit_N == 3.0 and sdk.get_max_force() == 3.0


def test_a_bad_force_limit_is_rejected():
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            ForceDimensionDevice(force_limit_N=bad)


def test_calls_on_a_closed_device_raise():
    d = ForceDimensionDevice()
    with pytest.raises(DeviceError, match="not open"):
        d.position()
    d.enable_force(False)  # nothing to turn off: fine
    d.close()


# ------------------------------------------------------------------ the loop's calls


def test_position_and_velocity_in_si_units(sdk: FakeSDK, dev: ForceDimensionDevice):
    sdk.set_position(0.012, -0.034, 0.056)
    sdk.set_velocity(-0.1, 0.2, 0.3)
    assert dev.position() == (0.012, -0.034, 0.056)
    assert dev.velocity() == (-0.1, 0.2, 0.3)


def test_force_reaches_the_device_only_while_enabled(sdk: FakeSDK, dev: ForceDimensionDevice):
    dev.set_force((1.0, 2.0, 3.0))
    assert sdk.commanded() == (1.0, 2.0, 3.0) and sdk.force() == (0.0, 0.0, 0.0)
    dev.enable_force(True)
    assert sdk.force_enabled() == 1 and dev.forces_enabled
    assert sdk.force() == (0.0, 0.0, 0.0)  # enabling zeroed the stale command
    dev.set_force((1.0, -2.0, 0.5))
    assert sdk.force() == (1.0, -2.0, 0.5)
    dev.enable_force(False)
    assert sdk.force_enabled() == 0 and sdk.force() == (0.0, 0.0, 0.0)


def test_force_norm_is_clipped_to_the_limit(sdk: FakeSDK, dev: ForceDimensionDevice):
    dev.enable_force(True)
    dev.set_force((30.0, 40.0, 0.0))  # 50 N, limit 20 N
    f = sdk.force()
    assert norm(f) == pytest.approx(20.0) and f == pytest.approx((12.0, 16.0, 0.0))
    assert dev.last_force == pytest.approx((12.0, 16.0, 0.0))
    dev.set_force((0.0, 0.0, -19.5))  # under the limit: unchanged
    assert sdk.force() == (0.0, 0.0, -19.5)


def test_a_warning_code_is_not_an_error(sdk: FakeSDK):
    # Above the delta.3's 20 N the fake answers DHD_MOTOR_SATURATED (2), a warning.
    with ForceDimensionDevice(force_limit_N=25.0) as d:
        d.enable_force(True)
        d.set_force((0.0, 0.0, 30.0))
        assert sdk.force() == pytest.approx((0.0, 0.0, 25.0)) and sdk.force_enabled() == 1


def test_a_non_finite_force_disables_forces(sdk: FakeSDK, dev: ForceDimensionDevice):
    dev.enable_force(True)
    dev.set_force((1.0, 1.0, 1.0))
    with pytest.raises(DeviceError, match="non-finite"):
        dev.set_force((math.nan, 0.0, 0.0))
    assert sdk.force_enabled() == 0 and sdk.force() == (0.0, 0.0, 0.0)


def test_buttons(sdk: FakeSDK, dev: ForceDimensionDevice):
    assert dev.buttons() == 0
    sdk.set_buttons(0b101)
    assert dev.buttons() == 5


def test_velocity_timeout_keeps_the_last_estimate(sdk: FakeSDK, dev: ForceDimensionDevice):
    dev.enable_force(True)
    sdk.set_velocity(0.1, 0.0, 0.0)
    assert dev.velocity() == (0.1, 0.0, 0.0)
    sdk.set_velocity(9.0, 9.0, 9.0)
    sdk.fail_on("dhdGetLinearVelocity", DHD_ERROR_TIMEOUT)
    assert dev.velocity() == (0.1, 0.0, 0.0)
    assert sdk.force_enabled() == 1  # not a fault
    sdk.fail_on("dhdGetLinearVelocity", DHD_ERROR_COM)
    with pytest.raises(DeviceError, match="read velocity failed: communication error"):
        dev.velocity()
    assert sdk.force_enabled() == 0


# ------------------------------------------------------------------ errors and safety


def test_an_error_code_raises_with_the_sdk_text_and_forces_go_off(
    sdk: FakeSDK, dev: ForceDimensionDevice
):
    dev.enable_force(True)
    dev.set_force((0.0, 0.0, 4.0))
    assert sdk.force() == (0.0, 0.0, 4.0)
    sdk.fail_next(DHD_ERROR_COM)
    with pytest.raises(
        DeviceError,
        match=r"read position failed: communication error "
        r"\(dhd error 2\); forces disabled",
    ):
        dev.position()
    assert sdk.force_enabled() == 0 and sdk.force() == (0.0, 0.0, 0.0)
    assert not dev.forces_enabled


def test_a_failing_set_force_turns_forces_off(sdk: FakeSDK, dev: ForceDimensionDevice):
    dev.enable_force(True)
    sdk.fail_on("dhdSetForce", DHD_ERROR_COM)
    with pytest.raises(DeviceError, match="set force failed"):
        dev.set_force((0.0, 0.0, 2.0))
    assert sdk.force_enabled() == 0


def test_service_loop_pattern_keeps_the_first_error(sdk: FakeSDK, dev: ForceDimensionDevice):
    """The master service does `enable_force(True); try: loop finally: enable_force(False)`:
    after a device error the `finally` must not replace it with a second one."""
    sdk.set_position(0.0, 0.0, 0.02)
    with pytest.raises(DeviceError, match="read position failed"):
        dev.enable_force(True)
        try:
            for i in range(100):
                dev.poll(i * 1_000_000)
                p, _v = dev.position(), dev.velocity()
                dev.set_force((0.0, 0.0, -100.0 * (p[2] - 0.02) - 1.0))
                if i == 50:
                    sdk.fail_next(DHD_ERROR_COM)  # the next call: dhdGetPosition
                    sdk.fail_on("dhdEnableForce", DHD_ERROR_COM, -1)  # and off fails too
        finally:
            dev.enable_force(False)
    assert "dhdGetPosition" in sdk.calls()


def test_an_exception_in_a_with_block_turns_forces_off_and_closes(sdk: FakeSDK):
    with pytest.raises(RuntimeError, match="controller bug"):
        with ForceDimensionDevice() as d:
            d.enable_force(True)
            d.set_force((1.0, 0.0, 0.0))
            assert sdk.force() == (1.0, 0.0, 0.0)
            raise RuntimeError("controller bug")
    # The fake's dhdClose leaves forces as they are: the driver turned them off itself.
    assert sdk.force_enabled() == 0 and sdk.is_open() == 0 and not d.is_open
    calls = sdk.calls()
    assert calls[-2:] == ["dhdEnableForce(0)", "dhdClose"]


def test_a_close_failure_does_not_hide_the_exception_that_ended_the_block(sdk: FakeSDK):
    with pytest.raises(RuntimeError, match="original"):
        with ForceDimensionDevice():
            sdk.fail_on("dhdClose", DHD_ERROR_COM)
            raise RuntimeError("original")


def test_close_twice_is_safe(sdk: FakeSDK):
    d = ForceDimensionDevice()
    d.open()
    d.enable_force(True)
    d.close()
    d.close()
    assert sdk.calls().count("dhdClose") == 1
    assert sdk.force_enabled() == 0 and sdk.open_count() == 0
    d.open()  # and it can be opened again
    assert d.is_open and sdk.force_enabled() == 0
    d.close()


def test_close_reports_a_failure_after_trying_everything(sdk: FakeSDK):
    d = ForceDimensionDevice()
    d.open()
    d.enable_force(True)
    sdk.fail_on("dhdEnableForce", DHD_ERROR_COM, -1)
    with pytest.raises(DeviceError, match="disabling forces failed"):
        d.close()
    calls = sdk.calls()
    assert "dhdStop" in calls and calls[-1] == "dhdClose"  # stop: forces off another way
    assert sdk.force_enabled() == 0 and not d.is_open
    sdk.fail_on("dhdEnableForce", 0, 0)
    d.close()  # already closed: nothing more


# ------------------------------------------------------------------ fresh processes


def _run(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    env = {**env, "PYTHONPATH": os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


OPEN_AND_REPORT = """
    from devices.forcedimension import ForceDimensionDevice
    from devices.interfaces import DeviceError
    try:
        with ForceDimensionDevice() as d:
            print("OPEN", d.type_name, d.serial_number, d.force_limit_N)
    except DeviceError as e:
        print("ERROR", e)
"""


def _one_error_line(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ERROR "), r.stdout
    return lines[0][len("ERROR ") :]


@pytest.mark.slow
@needs_fdc
def test_a_fresh_process_finds_the_fake_through_fdsdk(sdk_root: Path):
    r = _run(OPEN_AND_REPORT, build.fake_env(sdk_root))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "OPEN delta.3 10001 20.0"


@pytest.mark.slow
@needs_fdc
@no_system_sdk
def test_missing_sdk_is_one_line(tmp_path: Path):
    msg = _one_error_line(_run(OPEN_AND_REPORT, build.fake_env(tmp_path)))
    assert msg.startswith("Force Dimension SDK not found")
    assert "install ammt[forcedimension] and set FDSDK" in msg
    assert "Could not find libdrd" in msg  # the package's own diagnosis, kept on the line


@pytest.mark.slow
@needs_fdc
@no_system_sdk
def test_an_sdk_older_than_3_16_is_rejected_in_one_line(sdk_root: Path):
    env = build.fake_env(sdk_root, FAKE_FDSDK_VERSION="3.14.0.0")
    msg = _one_error_line(_run(OPEN_AND_REPORT, env))
    assert msg.startswith("Force Dimension SDK not found") and "3.14" in msg


@pytest.mark.slow
def test_package_not_installed_is_one_line(tmp_path: Path):
    blocker = """
        import sys
        class _Hide:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "forcedimension_core":
                    raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        sys.meta_path.insert(0, _Hide())
    """
    msg = _one_error_line(
        _run(textwrap.dedent(blocker) + textwrap.dedent(OPEN_AND_REPORT), build.fake_env(tmp_path))
    )
    assert msg.startswith("Force Dimension SDK not found")
    assert "forcedimension-core package is not installed" in msg


@pytest.mark.slow
@needs_fdc
@no_system_sdk
def test_a_library_missing_a_declared_function_is_one_line(sdk_root: Path, tmp_path: Path):
    # An SDK of another version may lack a function the bindings declare at import.
    # (sdk_root only for its skip without gcc.)
    src = tmp_path / "libdrd_missing.c"
    src.write_text(
        "\n".join(
            ln
            for ln in gen_symbols.C_SOURCE.read_text().splitlines()
            if not ln.startswith("FDAPI int drdStop(")
        )
    )
    root = tmp_path / "sdk"
    build.build_fake_sdk(root, source=src)
    msg = _one_error_line(_run(OPEN_AND_REPORT, build.fake_env(root)))
    assert msg.startswith("Force Dimension SDK unusable") and "drdStop" in msg


@pytest.mark.slow
@needs_fdc
@no_system_sdk
def test_open_retries_the_import_after_fdsdk_is_fixed(sdk_root: Path, tmp_path: Path):
    attempt = textwrap.dedent(OPEN_AND_REPORT)
    code = (
        f"import os\nos.environ['FDSDK'] = {str(tmp_path)!r}\n{attempt}"
        f"os.environ['FDSDK'] = {str(sdk_root)!r}\n{attempt}"
    )
    r = _run(code, build.fake_env(tmp_path))
    assert r.returncode == 0, r.stderr
    first, second = r.stdout.splitlines()
    assert first.startswith("ERROR Force Dimension SDK not found")
    assert second == "OPEN delta.3 10001 20.0"
