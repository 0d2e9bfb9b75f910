"""Driver registry: built-in drivers by name as (module, class) strings, extended by the
``edge.drivers`` entry-point group, imported lazily so an optional protocol stack loads
only when a configuration uses it (the python-can interfaces pattern).

A third-party package registers ``mydriver = mypkg.module:MyDriver`` under
``[project.entry-points."edge.drivers"]``.
"""

from __future__ import annotations

import importlib
from functools import cache
from importlib.metadata import entry_points

from edge.errors import ConfigError

from .base import Driver, Quality, Reading, TagBinding

BUILTIN_DRIVERS: dict[str, tuple[str, str]] = {
    "simulator": ("drivers.simulator", "SimulatorDriver"),
    "modbus": ("drivers.modbus", "ModbusDriver"),
    "can": ("drivers.can", "CanDriver"),
    "opcua": ("drivers.opcua", "OpcUaDriver"),
}

__all__ = ["BUILTIN_DRIVERS", "Driver", "Quality", "Reading", "TagBinding", "available_drivers", "load_driver_class"]


@cache
def _entry_point_drivers() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group="edge.drivers")}


def available_drivers() -> list[str]:
    """Names a configuration may use as a driver ``type``."""
    return sorted(set(BUILTIN_DRIVERS) | set(_entry_point_drivers()))


def load_driver_class(name: str) -> type[Driver]:
    """Import and return the driver class registered as ``name``."""
    if name in BUILTIN_DRIVERS:
        module_name, class_name = BUILTIN_DRIVERS[name]
    elif name in _entry_point_drivers():
        module_name, _, class_name = _entry_point_drivers()[name].partition(":")
    else:
        raise ConfigError(f"unknown driver type {name!r}; available: {', '.join(available_drivers())}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"driver {name!r} needs a package that is not installed: {exc}") from exc
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise ConfigError(f"driver {name!r}: {module_name}:{class_name} is not a Driver class")
    return cls
