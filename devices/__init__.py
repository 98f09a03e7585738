"""Device interfaces and (in later releases) real drivers. See `devices.interfaces`."""

from devices.interfaces import DeviceError, ForceSensor, HapticDevice, Robot

__all__ = ["DeviceError", "ForceSensor", "HapticDevice", "Robot"]
