"""Two emulated CAN buses in front of one arm, and a holding command, for driver tests."""

from __future__ import annotations

import uuid

import numpy as np

from drivers.base import JointCommand
from runtime.config import config_from_dict, load_config

HOST_ID = 0


def two_buses(mapping: dict | None = None, **mit_can: object) -> tuple[object, list[str]]:
    """The two-link arm of can-emulated, horizontal (no gravity in the plane), one motor on each
    of two buses, both motors id 1; the config and the buses' channels."""
    tag = uuid.uuid4().hex[:8]
    channels = [f"bus-a-{tag}", f"bus-b-{tag}"]
    data = load_config("can-emulated").to_dict()
    mc = data["driver"]["mit_can"]
    for key in ("interface", "channel", "bitrate"):
        mc.pop(key)
    mc["buses"] = [{"channel": channels[0], "motor_ids": [1]},
                   {"channel": channels[1], "motor_ids": [1]}]
    mc.update(mapping or {})
    mc.update(mit_can)
    data["arm"]["plane"] = "horizontal"
    return config_from_dict(data), channels


MAPPED = {"direction": [1, -1], "gear_ratio": [1.0, 2.0], "zero_offset": [0.0, 0.1]}


def hold(q: tuple[float, float], kp=(50.0, 40.0), kd=(3.0, 8.0), tau=(0.0, 0.0)) -> JointCommand:
    return JointCommand(np.array(q), np.zeros(2), np.array(kp), np.array(kd), np.array(tau))
