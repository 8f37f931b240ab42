"""The ``[driver.mit_can]`` configuration section (no python-can import here)."""

from __future__ import annotations

from dataclasses import dataclass

from runtime.configschema import spec


@dataclass(frozen=True)
class MitCanConfig:
    """Bus and motors, in python-can's usual terms (interface, channel, bitrate).

    ``emulator = true`` starts the in-process motor emulator on the same bus (python-can's
    ``virtual`` interface), with the sim driver's physics behind it.
    """

    interface: str = "virtual"
    channel: str = "malc0"
    bitrate: int = spec(1_000_000, min=10_000, max=8_000_000)
    motor_ids: list[int] = spec([1, 2], min=1, max=0x7FF)
    models: list[str] = spec(["AK10-9", "AK80-9"])
    host_id: int = spec(0, min=0, max=0x7FF, help="identifier the motors reply on")
    reply_length: int = spec(8, min=6, max=8)
    reply_timeout_us: int = spec(600, min=50, max=100_000, help="deadline inside the tick")
    max_missed: int = spec(5, min=1, max=1000, help="consecutive missed replies that abort")
    emulator: bool = True
    emulator_mode: str = "lockstep"
