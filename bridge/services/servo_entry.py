"""The servo process's entry point: `servo_main` runs the loop of its spec's role
(`bridge.services.master_servo`, `bridge.services.slave_servo`, both built on
`bridge.services.servo_proc`), so neither role's module and the base import each other."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys

from bridge.services.master_servo import MasterServo
from bridge.services.servo_proc import FAILED, PipeLogHandler, ServoRole, ServoSpec
from bridge.services.shm import Channel
from bridge.services.slave_servo import SlaveServo
from devices.interfaces import DeviceError

log = logging.getLogger("ammt.servo")


def servo_role(name: str) -> type[ServoRole]:
    """The loop of role `name` ("master", "slave")."""
    roles: dict[str, type[ServoRole]] = {"master": MasterServo, "slave": SlaveServo}
    if name not in roles:
        raise ValueError(f"no servo role {name!r}")
    return roles[name]


def servo_main(spec: ServoSpec) -> None:
    """The servo process's entry point (spawned)."""
    role_name = f"{spec.role}-servo"
    if spec.log_fd is not None:
        fd = spec.log_fd.fileno()
        os.set_blocking(fd, False)
        from bridge.services.lograte import limit_repeats

        h = PipeLogHandler(fd)
        h.setFormatter(
            logging.Formatter(
                f"ammt-{role_name} %(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S"
            )
        )
        root = logging.getLogger()
        root.handlers[:] = [limit_repeats(h)]
        root.setLevel(logging.DEBUG if spec.verbose else logging.INFO)
    else:
        from bridge.services.common import setup_logging

        setup_logging(role_name, spec.verbose)
    stop = {"signal": 0}

    def on_signal(signum, frame):  # noqa: ARG001
        stop["signal"] = signum

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    role_cls = servo_role(spec.role)
    ch = Channel(role_cls.layout(), spec.shm_name)
    wake = spec.wake_fd.fileno()
    os.set_blocking(wake, False)
    role = role_cls(spec, ch, wake, stop)
    code = 0
    try:
        role.run()
    except BaseException as e:  # noqa: BLE001 - reported to the network, then re-raised
        code = 1
        msg = str(e) if isinstance(e, DeviceError) else f"{type(e).__name__}: {e}"
        with contextlib.suppress(Exception):
            ch.write_extras({**role.extras, "error": f"servo: {msg}"})
            role.write_status(FAILED)
        if not isinstance(e, (DeviceError, KeyboardInterrupt)):
            log.exception("the servo failed")
    finally:
        ch.close()
    sys.exit(code)
