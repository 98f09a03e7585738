"""`ammt devices check -c CONFIG`: open each configured device, say what was found or, in
one line, what is wrong."""

from __future__ import annotations

import time

from bridge.app.registry import DRIVERS, _construct, driver_config, make_robot_and_sensor
from devices.interfaces import DeviceError


def _fmt(v) -> str:
    return "(" + ", ".join(f"{c:.4f}" for c in v) + ")"


def describe(kind: str, name: str, dev) -> str:
    """What an open device reports about itself."""
    time.sleep(0.3)  # let streaming devices deliver a few samples
    dev.poll(time.monotonic_ns())
    if kind == "device":
        t = getattr(dev, "type_name", "simulated device")
        serial = getattr(dev, "serial_number", None)
        return (f"{t}" + (f" (serial {serial})" if serial is not None else "")
                + f", position {_fmt(dev.position())} m")
    if kind == "robot":
        st = dev.status() if hasattr(dev, "status") else {}
        extra = (f", session {st.get('session_state')}, quality {st.get('quality')}, send "
                 f"period {st.get('send_period_ms')} ms, commanding {st.get('commanding')}"
                 if st else "")
        return f"tool at {_fmt(dev.position())} m" + extra
    st = dev.stats() if hasattr(dev, "stats") else {}
    extra = f", {st.get('rate_hz', 0):.0f} Hz, {st.get('gaps', 0)} gaps" if st else ""
    return f"force {_fmt(dev.read())} N" + extra


def check(doc: dict) -> list[tuple[str, str, bool, str]]:
    """(table, driver, ok, message) for every device table in a config document."""
    kinds = [k for k in DRIVERS if k in doc]
    if not kinds:
        raise ValueError("the config has no [device], [robot] or [sensor] table")
    sim = doc.get("sim", {})
    results = []
    cfgs = {k: driver_config(k, doc[k]) for k in kinds}
    if {"robot", "sensor"} & set(kinds):
        from bridge.app.registry import DriverConfig

        robot = cfgs.get("robot", DriverConfig())
        sensor = cfgs.get("sensor", DriverConfig())
        if robot.driver == "sim" and sensor.driver == "sim":
            try:
                r, s = make_robot_and_sensor(robot, sensor, env=sim.get("env", "quadratic"),
                                             task=sim.get("task", "press"))
                with r, s:
                    results.append(("robot", "sim", True, describe("robot", "sim", r)))
                    results.append(("sensor", "sim", True, describe("sensor", "sim", s)))
            except DeviceError as e:
                results.append(("robot", "sim", False, str(e)))
            kinds = [k for k in kinds if k not in ("robot", "sensor")]
    for kind in kinds:
        dc = cfgs[kind]
        if dc.driver == "sim":
            if kind == "device":
                from bridge.app.registry import make_haptic

                dev = make_haptic(dc, task=sim.get("task", "press"))
                with dev:
                    results.append((kind, "sim", True, describe(kind, "sim", dev)))
            else:
                results.append((kind, "sim", False, "a simulated robot and sensor go together: "
                                "set driver = \"sim\" in both [robot] and [sensor]"))
            continue
        try:
            dev = _construct(kind, dc)
            with dev:
                results.append((kind, dc.driver, True, describe(kind, dc.driver, dev)))
        except DeviceError as e:
            results.append((kind, dc.driver, False, str(e).splitlines()[0]))
    return results
