"""Force Dimension haptic devices (delta.3, omega.x, sigma.x, ...) through forcedimension-core.

`ForceDimensionDevice` is the `HapticDevice` the master service drives at 1 kHz. It uses the
unofficial Python bindings `forcedimension-core` (PyPI, LGPL-3.0, Python < 3.13, installed
by the `ammt[forcedimension]` extra) over the vendor's SDK library `libdrd`, which the
bindings load when they are first imported: from `$FDSDK/lib/release/lin-<machine>-gcc/`
(`libdrd.so.*`), `~/.local/lib` or `/usr/local/lib`, SDK 3.16 or newer. The import is lazy
(in `open()`), so ammt works without either, and a missing package or library is one
`DeviceError` line saying what to install and set.

Units: the SDK reports positions in m and the linear velocity in m/s and takes forces in N
(forcedimension-core's documentation of dhdGetPosition, dhdGetLinearVelocity, dhdSetForce), in
the device's own frame, which is what the services use; no conversion is needed.

Safety, because a haptic device pushes a person's hand:
- forces are off after `open()` (disabled explicitly: we do not rely on the device's state
  at connection) and come on only through `enable_force(True)`, which the master service
  calls while its loop runs; enabling first zeroes the commanded force so a stale command
  from before is never applied;
- `set_force` clips the vector's norm to `force_limit_N` (keeping its direction) and also
  sets the SDK's own limit (dhdSetMaxForce) to the same value; a non-finite command disables
  forces and raises;
- any failing SDK call (return code -1, or an exception from the bindings) disables forces
  before `DeviceError` is raised with the SDK's error text; codes > 0 are warnings (e.g.
  DHD_MOTOR_SATURATED, TIMEGUARD) and pass;
- `close()` and leaving a `with` block, also through an exception, disable forces and close
  the device; `close()` is safe to call twice.

One exception to "every error raises": dhdGetLinearVelocity fails with DHD_ERROR_TIMEOUT when
the position was not read at least twice within the estimator's window (20 ms by default),
e.g. on the first read after a pause; `velocity()` then returns the last good estimate
(zero at first) instead of stopping the loop.

Calls are not thread-safe: use one device object from one thread (the control loop).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import platform
import sys
from collections.abc import Callable
from types import ModuleType, TracebackType
from typing import Any

from devices.interfaces import DeviceError, HapticDevice, Vec3

log = logging.getLogger(__name__)

SDK_HINT = "install ammt[forcedimension] and set FDSDK to the SDK folder"

# Rated continuous force of each device type (N), keyed by forcedimension-core's DeviceType
# names. Source: Force Dimension's and Novint's product data sheets (continuous force:
# delta.3 20 N, omega.3/6/7 12 N, sigma.7 20 N; Novint Falcon about 9 N); an assumption to be
# checked against the device's own manual before relying on it. It is the default
# `force_limit_N`; a type not listed gets the smallest value here (conservative).
RATED_FORCE_N: dict[str, float] = {
    "DELTA3": 20.0,
    "OMEGA3": 12.0,
    "OMEGA6_RIGHT": 12.0,
    "OMEGA6_LEFT": 12.0,
    "OMEGA7_RIGHT": 12.0,
    "OMEGA7_LEFT": 12.0,
    "SIGMA7_RIGHT": 20.0,
    "SIGMA7_LEFT": 20.0,
    "FALCON": 8.9,
}
FALLBACK_FORCE_N = min(RATED_FORCE_N.values())

_ZERO: Vec3 = (0.0, 0.0, 0.0)


def rated_force_N(device_type: Any) -> float:
    """The default force limit for a DeviceType (an IntEnum member, or None if unknown)."""
    name = getattr(device_type, "name", None)
    return RATED_FORCE_N.get(name, FALLBACK_FORCE_N) if name else FALLBACK_FORCE_N


def _load_sdk() -> tuple[ModuleType, ModuleType]:
    """Import forcedimension-core (`dhd`, `constants`), turning every way it can fail into
    one DeviceError line.

    The bindings load libdrd at import and, when that fails, write why to stderr and raise a
    generic ImportError; the stderr text is captured and put into the message instead. On any
    failure the partly imported modules are dropped, so a later `open()` (after fixing
    FDSDK) imports again; a library that did load stays mapped in the process, unused.
    """
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            # forcedimension-core ships neither stubs nor a py.typed marker
            from forcedimension_core import constants, dhd  # type: ignore[import-untyped]
    except (ImportError, AttributeError, OSError) as e:
        for name in [m for m in sys.modules if m.split(".")[0] == "forcedimension_core"]:
            del sys.modules[name]
        raise _sdk_error(e, err.getvalue()) from None
    return dhd, constants


def _sdk_error(e: BaseException, stderr_text: str) -> DeviceError:
    """The one-line DeviceError for an exception importing forcedimension-core."""
    if isinstance(e, ModuleNotFoundError):
        if (e.name or "").split(".")[0] == "forcedimension_core":
            return DeviceError(
                "Force Dimension SDK not found: the forcedimension-core package "
                f"is not installed (Python < 3.13); {SDK_HINT}"
            )
        return DeviceError(
            f"Force Dimension SDK unusable: forcedimension-core needs a missing "
            f"module ({e}); {SDK_HINT}"
        )
    if isinstance(e, ImportError):  # the bindings' own "problems loading libdrd"
        why = " ".join(stderr_text.split()) or "libdrd could not be loaded"
        where = f"$FDSDK/lib/release/lin-{platform.machine()}-gcc/libdrd.so.*"
        return DeviceError(
            f"Force Dimension SDK not found ({why}); {SDK_HINT} "
            f"(the library is looked for in {where}, SDK >= 3.16)"
        )
    # AttributeError/OSError: a libdrd that lacks a function the bindings declare at import
    # (an SDK too old or too new for this forcedimension-core).
    return DeviceError(
        f"Force Dimension SDK unusable: {' '.join(str(e).split())}; {SDK_HINT} (SDK >= 3.16)"
    )


class ForceDimensionDevice(HapticDevice):
    """A Force Dimension haptic master.

    serial: the device's serial number; None opens the first available device.
    force_limit_N: the largest force norm ever commanded (N); None: the device type's rated
        continuous force (`RATED_FORCE_N`, e.g. delta.3: 20 N), known after `open()`.
    gravity_compensation: let the device's controller compensate the handle's weight (on:
        the operator feels only the rendered force, as the paper's Delta3 set-up does).

    After `open()`: `type_name` (the SDK's name, e.g. "delta.3"), `device_type`
    (forcedimension-core's DeviceType, None for a type it does not know), `serial_number`
    (None where the model cannot tell), `device_id` (the SDK's device ID).

    `poll()` is the interface's no-op: the SDK's calls are synchronous USB transactions, and
    the device's controller runs its own loop, so there is nothing to service between them.
    """

    def __init__(
        self,
        serial: int | None = None,
        force_limit_N: float | None = None,
        gravity_compensation: bool = True,
    ) -> None:
        if force_limit_N is not None and not (math.isfinite(force_limit_N) and force_limit_N > 0):
            raise ValueError(f"force_limit_N must be a positive number, got {force_limit_N!r}")
        self.serial = serial
        self.force_limit_N = force_limit_N
        self.gravity_compensation = gravity_compensation
        self.type_name: str | None = None
        self.device_type: Any = None
        self.serial_number: int | None = None
        self.device_id: int | None = None
        self.last_force: Vec3 = _ZERO
        self._dhd: ModuleType | None = None
        self._errors: Any = None  # forcedimension_core.constants.ErrorNum
        self._forces_on = False
        self._faulted = False
        self._v_last: Vec3 = _ZERO

    # ------------------------------------------------------------------ state

    @property
    def is_open(self) -> bool:
        return self.device_id is not None

    @property
    def forces_enabled(self) -> bool:
        """Whether this driver last enabled forces (and has not disabled them since)."""
        return self._forces_on

    # ------------------------------------------------------------------ open / close

    def open(self) -> None:
        """Connect, check the device, turn forces off, set gravity compensation and the
        force limit. Raises DeviceError (the device is left closed) on any failure."""
        if self.is_open:
            return
        dhd, constants = _load_sdk()
        self._dhd, self._errors = dhd, constants.ErrorNum
        self._faulted = False
        count = self._call("device count", dhd.getDeviceCount)
        if count == 0:
            raise DeviceError("no Force Dimension device found")
        if self.serial is None:
            dev_id = self._sdk("open", dhd.open)
        else:
            dev_id = self._sdk("open", dhd.openSerial, int(self.serial))
        if dev_id < 0:
            code, text = self._last_error()
            if code == self._errors.NO_DEVICE_FOUND:
                if self.serial is None:
                    raise DeviceError("no Force Dimension device found")
                raise DeviceError(
                    f"no Force Dimension device found with serial {self.serial} ({count} connected)"
                )
            raise DeviceError(f"Force Dimension open failed: {text}")
        self.device_id = dev_id
        try:
            self._configure(dhd, dev_id)
        except BaseException:
            self._release(raise_errors=False)
            raise
        log.info(
            "opened %s (serial %s, device %d), force limit %.1f N, gravity compensation %s",
            self.type_name,
            self.serial_number,
            dev_id,
            self.force_limit_N,
            "on" if self.gravity_compensation else "off",
        )

    def _configure(self, dhd: ModuleType, dev_id: int) -> None:
        # Forces off first: whatever state the device came up in, nothing is applied until
        # enable_force(True).
        self._call("disable forces", dhd.enableForce, False, dev_id)
        self._forces_on = False
        name = self._sdk("read system name", dhd.getSystemName, dev_id)
        if name is None:
            self._fail("read system name")
        self.type_name = name
        try:
            self.device_type = dhd.getSystemType(dev_id)
        except ValueError:
            # Not in this forcedimension-core's DeviceType (or -1): the name still tells.
            self.device_type = None
        except Exception as e:
            self._fault()
            raise DeviceError(f"Force Dimension read system type failed: {e}") from e
        sn = self._sdk("read serial number", dhd.getSerialNumber, dev_id)
        self.serial_number = sn if sn >= 0 else None
        self._call(
            "set gravity compensation",
            dhd.setGravityCompensation,
            bool(self.gravity_compensation),
            dev_id,
        )
        if self.force_limit_N is None:
            self.force_limit_N = rated_force_N(self.device_type)
        self._call("set force limit", dhd.setMaxForce, float(self.force_limit_N), dev_id)
        self._call("set force", dhd.setForce, _ZERO, dev_id)
        self.last_force = _ZERO

    def close(self) -> None:
        """Disable forces and close the device. Safe to call twice; raises DeviceError (after
        doing every step) if the SDK reported a failure."""
        self._release(raise_errors=True)

    def _release(self, raise_errors: bool) -> None:
        dev_id, dhd = self.device_id, self._dhd
        if dev_id is None or dhd is None:
            return
        problems = []
        if not self._quiet(dhd.enableForce, False, dev_id):
            problems.append(f"disabling forces failed ({self._last_error()[1]})")
            # Another way to take the forces off: stop puts the device in brake mode.
            if not self._quiet(dhd.stop, dev_id):
                problems.append(f"stopping failed ({self._last_error()[1]})")
        self._forces_on = False
        if not self._quiet(dhd.close, dev_id):
            problems.append(f"closing failed ({self._last_error()[1]})")
        self.device_id = None
        if problems:
            msg = f"Force Dimension {self.type_name or 'device'}: {'; '.join(problems)}"
            if raise_errors:
                raise DeviceError(msg)
            log.error("%s", msg)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Close always; a failure to close must not hide the exception that ended the block.
        try:
            self.close()
        except DeviceError as e:
            if exc is None:
                raise
            log.error("while handling %s: %s", type(exc).__name__, e)

    # ------------------------------------------------------------------ the loop's calls

    def position(self) -> Vec3:
        """End-effector position (m)."""
        dev_id = self._require_open()
        out = [0.0, 0.0, 0.0]
        self._call("read position", self._api.getPosition, out, dev_id)
        return (out[0], out[1], out[2])

    def velocity(self) -> Vec3:
        """End-effector linear velocity (m/s), the SDK's windowed estimate."""
        dev_id = self._require_open()
        out = [0.0, 0.0, 0.0]
        rc = self._sdk("read velocity", self._api.getLinearVelocity, out, dev_id)
        if rc < 0:
            code, _ = self._last_error()
            if code == self._errors.TIMEOUT:
                return self._v_last  # estimator not ready: see the module docstring
            self._fail("read velocity")
        self._v_last = (out[0], out[1], out[2])
        return self._v_last

    def set_force(self, f: Vec3) -> None:
        """Command the force on the operator's hand (N), its norm clipped to force_limit_N.
        Applied only while forces are enabled."""
        dev_id = self._require_open()
        try:
            fx, fy, fz = (float(c) for c in f)
        except (TypeError, ValueError) as e:
            self._fault()
            raise DeviceError(f"bad force command {f!r} ({e}); forces disabled") from None
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            self._fault()
            raise DeviceError(f"non-finite force command {f!r}; forces disabled")
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        assert self.force_limit_N is not None  # open() sets it before the device is open
        limit = float(self.force_limit_N)
        if norm > limit:
            s = limit / norm
            fx, fy, fz = fx * s, fy * s, fz * s
        self._call("set force", self._api.setForce, (fx, fy, fz), dev_id)
        self.last_force = (fx, fy, fz)

    def enable_force(self, on: bool) -> None:
        """Turn forces on (after zeroing the command) or off. Off on a closed device is a
        no-op (close() already turned them off); off after a failure never raises (forces
        were already turned off, and the original error is what matters)."""
        if not on:
            if not self.is_open:
                return
            if self._faulted:
                self._quiet(self._api.enableForce, False, self.device_id)
            else:
                self._call("disable forces", self._api.enableForce, False, self.device_id)
            self._forces_on = False
            return
        dev_id = self._require_open()
        self._call("set force", self._api.setForce, _ZERO, dev_id)
        self.last_force = _ZERO
        self._call("enable forces", self._api.enableForce, True, dev_id)
        self._forces_on = True
        self._faulted = False

    def buttons(self) -> int:
        """The button bitmask (bit i set: button i pressed)."""
        dev_id = self._require_open()
        return int(self._sdk("read buttons", self._api.getButtonMask, dev_id))

    # ------------------------------------------------------------------ helpers

    def _require_open(self) -> int:
        if self.device_id is None:
            raise DeviceError("Force Dimension device is not open")
        return self.device_id

    @property
    def _api(self) -> ModuleType:
        """The bindings' `dhd` module; open() loads it before the device counts as open."""
        if self._dhd is None:
            raise DeviceError("Force Dimension device is not open")
        return self._dhd

    def _sdk(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Call the bindings; an exception from them (ctypes argument errors, unknown enum
        values) disables forces and becomes a DeviceError."""
        try:
            return fn(*args)
        except Exception as e:
            self._fault()
            raise DeviceError(f"Force Dimension {what} failed: {e}; forces disabled") from e

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> int:
        """`_sdk` for calls returning an SDK status: -1 disables forces and raises with the
        SDK's error text; 0 and warnings (> 0) return it."""
        rc = self._sdk(what, fn, *args)
        if rc < 0:
            self._fail(what)
        return rc

    def _fail(self, what: str) -> None:
        _, text = self._last_error()
        self._fault()
        suffix = "; forces disabled" if self.is_open else ""
        raise DeviceError(f"Force Dimension {what} failed: {text}{suffix}")

    def _last_error(self) -> tuple[int | None, str]:
        """(code, "text (dhd error N)") of the SDK's last error in this thread."""
        dhd = self._dhd
        if dhd is None:  # the SDK was never loaded: nothing to ask
            return None, "unknown error"
        try:
            code = int(dhd.errorGetLast())
        except Exception:
            code = None
        try:
            text = dhd.errorGetLastStr()
        except Exception:
            text = "unknown error"
        return code, f"{text} (dhd error {code})" if code is not None else text

    def _fault(self) -> None:
        """Best effort forces off after a failure, keeping the failure's error code."""
        self._faulted = True
        self._forces_on = False
        if self.device_id is not None and self._dhd is not None:
            self._quiet(self._dhd.enableForce, False, self.device_id)

    @staticmethod
    def _quiet(fn: Callable[..., Any], *args: Any) -> bool:
        """Call without raising: True if it returned a non-negative status."""
        try:
            rc = fn(*args)
        except Exception:
            return False
        return rc is None or rc >= 0
