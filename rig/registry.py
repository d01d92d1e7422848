"""Driver selection by name: ``driver = "grbl"`` in the configuration picks a factory here.

Real drivers are known by module path and imported only when selected (a rig without a
serial port never imports pyserial). Other packages register their own drivers: the
simulator's ``sim.devices`` registers ``driver = "sim"`` for all four kinds when imported.

A factory is called as ``factory(name, section, description, context)``; `context` is a dict
shared by the four factories of one rig, so simulated devices can share one world.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable

from rig.errors import ConfigError
from rig.interfaces import Device

Factory = Callable[[str, Any, Any, dict], Device]

_FACTORIES: dict[tuple[str, str], Factory | str] = {
    ("turntable", "grbl"): "rig.drivers.grbl:GrblTurntable.from_config",
    ("arm", "modbus"): "rig.drivers.modbus_arm:ModbusArm.from_config",
    ("camera", "opencv"): "rig.drivers.opencv_camera:OpenCVCamera.from_config",
    ("projector", "framebuffer"): "rig.drivers.framebuffer:FramebufferProjector.from_config",
    # Registered by sim.devices on import; named here so a rig description alone can use it.
    ("turntable", "sim"): "sim.devices:SimTurntable.from_config",
    ("arm", "sim"): "sim.devices:SimArm.from_config",
    ("camera", "sim"): "sim.devices:SimCamera.from_config",
    ("projector", "sim"): "sim.devices:SimProjector.from_config",
}


def register(kind: str, driver: str, factory: Factory) -> None:
    """Make `driver` selectable for device `kind` ("turntable", "arm", "camera", "projector")."""
    _FACTORIES[(kind, driver)] = factory


def _resolve(spec: str) -> Factory:
    module, _, attr = spec.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def build_device(kind: str, section: Any, description: Any, context: dict) -> Device:
    """Instantiate the driver that `section.driver` names for device `kind` (not connected)."""
    key = (kind, section.driver)
    if key not in _FACTORIES:
        known = sorted(d for k, d in _FACTORIES if k == kind)
        raise ConfigError(f"[{kind}] driver = {section.driver!r} is unknown; known: {known}")
    factory = _FACTORIES[key]
    if isinstance(factory, str):
        try:
            factory = _resolve(factory)
        except ImportError as e:
            raise ConfigError(f"[{kind}] driver = {section.driver!r} cannot be loaded: {e}") from None
        _FACTORIES[key] = factory
    return factory(kind, section, description, context)
