"""malc drivers: the hardware boundary.

Drivers are found by name in a registry (``get_driver``). The built-in table names ``sim`` (a
PyBullet arm), ``mit-can`` (MIT-protocol motors on python-can) and ``cia402-can`` (CiA 402 drives
over CANopen, cyclic synchronous torque); packages extend it through the
``malc.drivers`` entry-point group. A driver module is imported only when asked for, so that the
CAN driver never imports PyBullet and vice versa.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from drivers.errors import BadInput

if TYPE_CHECKING:
    from drivers.base import Driver

BUILTIN_DRIVERS: dict[str, str] = {
    "sim": "drivers.sim.driver:SimDriver",
    "mit-can": "drivers.can.driver:MitCanDriver",
    "cia402-can": "drivers.can.cia402.driver:Cia402Driver",
}


def driver_names() -> list[str]:
    """Every driver name known: built-in and from entry points."""
    names = set(BUILTIN_DRIVERS)
    names.update(ep.name for ep in entry_points(group="malc.drivers"))
    return sorted(names)


def get_driver(name: str) -> type[Driver]:
    """The driver class registered under ``name``; an unknown name or import failure is BadInput."""
    target = BUILTIN_DRIVERS.get(name)
    if target is None:
        for ep in entry_points(group="malc.drivers"):
            if ep.name == name:
                target = ep.value
                break
    if target is None:
        raise BadInput(f"unknown driver {name!r} (known: {', '.join(driver_names())})")
    module_name, _, attr = target.partition(":")
    try:
        found = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise BadInput(f"driver {name!r} cannot be loaded: {exc}") from exc
    from drivers.base import Driver

    if not (isinstance(found, type) and issubclass(found, Driver)):
        raise BadInput(f"driver {name!r}: {target} is not a drivers.base.Driver subclass")
    return found
