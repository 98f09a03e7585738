"""Device interfaces and the drivers for real hardware.

- `devices.interfaces`: what the bridge programs against (`HapticDevice`, `Robot`,
  `ForceSensor`, `DeviceError`; SI units, context managers), re-exported here.
- `devices.forcedimension`: Force Dimension haptic masters over the vendor's SDK
  (forcedimension-core bindings).
- `devices.fri`: KUKA LBR iiwa over FRI 1.15 (`driver`: the `Robot`; `protocol`: the wire
  encoding; `kinematics`: the arm's kinematics and IK; `guard`: joint limit clamping).
- `devices.netft`: ATI Net F/T force/torque sensors over RDT.

The simulated drivers live in `sim_backends`; `bridge.app.registry` is the driver registry
that maps a config's driver names to these classes.
"""

from devices.interfaces import DeviceError, ForceSensor, HapticDevice, Robot

__all__ = ["DeviceError", "ForceSensor", "HapticDevice", "Robot"]
