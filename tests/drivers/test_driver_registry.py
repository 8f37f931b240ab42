"""The driver registry hands out Driver subclasses only; anything else is a one-line BadInput."""

from __future__ import annotations

import pytest

import drivers
from drivers.base import Driver
from runtime.errors import BadInput


def test_builtin_drivers_are_driver_subclasses():
    for name in ("sim", "mit-can", "cia402-can"):
        assert issubclass(drivers.get_driver(name), Driver)


def test_a_registered_name_that_is_not_a_driver_is_bad_input(monkeypatch):
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "not-a-driver", "runtime.errors:BadInput")
    with pytest.raises(BadInput, match="is not a drivers.base.Driver subclass"):
        drivers.get_driver("not-a-driver")
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "missing", "runtime.errors:NoSuchThing")
    with pytest.raises(BadInput, match="cannot be loaded"):
        drivers.get_driver("missing")
