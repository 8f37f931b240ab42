"""The records of malc's own per-tick channels, one type per channel (DESIGN.md, Channels).

Each type is the one definition of its channel: the writer's builder (``runtime.logs.messages``)
encodes its messages with the type's ``encode`` (exactly its fields, in order), the reader
(``runtime.logs.reader``) decodes them with its ``decode`` and reads them by its attributes, and
the shipped JSON Schema ``runtime/logs/schemas/<SCHEMA_NAME>.json`` is generated from its fields
(``runtime.schema``; ``tests/runtime/logs/test_schema_descriptions.py`` checks every file equals its
text). After changing a record, regenerate the files with::

    python -m runtime.logs.records          # writes runtime/logs/schemas/malc.*.json
    python -m runtime.logs.records --check  # exit 1 if a shipped file differs

Arrays are per joint in the arm's joint order, SI units; a non-finite value (a fault sample
the loop kept) is JSON ``null``, read back as NaN. Times are integer nanoseconds. The records
are slotted dataclasses, not frozen ones: the reader makes three per tick, and a frozen
dataclass costs about three times as much to make (1.1 against 0.3 us here); nothing keeps one
past its tick. ``JointCommand`` is the logged command, not ``drivers.base.JointCommand`` (the
arrays the loop hands a driver).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from runtime.schema import json_decoder, json_encoder, schema_field, schema_text
from runtime.trial import PHASES, TrialSummary

_TICK: dict[str, Any] = {"type": "integer", "minimum": 0}
_NS: dict[str, Any] = {"type": "integer"}
_SECONDS: dict[str, Any] = {"type": "number"}
#: Per joint; null where a value was not finite.
_ROW: dict[str, Any] = {"type": "array", "items": {"type": ["number", "null"]}}
#: Per joint, always finite (gains, limits).
_FINITE_ROW: dict[str, Any] = {"type": "array", "items": {"type": "number"}}


@dataclasses.dataclass(slots=True, kw_only=True)
class JointCommand:
    """The command of one tick, per joint in the arm's joint order: the driver applies
    tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff.

    ``/malc/command``: the command sent, the plan's feedforward clamped to the torque limit.
    ``t`` is not required: a message without it reads as NaN.
    """

    SCHEMA_NAME: ClassVar[str] = "malc.JointCommand"

    tick: int = schema_field(_TICK, "tick index in the trial")
    time_ns: int = schema_field(_NS, "actual time of the tick", unit="ns")
    t: float = schema_field(_SECONDS, "plan time since the trial's start", unit="s",
                            required=False, default=math.nan)
    q_ref: list[float | None] = schema_field(_ROW, "reference position per joint", unit="rad")
    qd_ref: list[float | None] = schema_field(_ROW, "reference velocity per joint", unit="rad/s")
    kp: list[float] = schema_field(_FINITE_ROW, "position gain per joint", unit="N m/rad")
    kd: list[float] = schema_field(_FINITE_ROW, "velocity gain per joint", unit="N m s/rad")
    tau_ff: list[float | None] = schema_field(_ROW, "feedforward torque per joint", unit="N m")

    encode: ClassVar[Callable[..., bytes]]
    decode: ClassVar[Callable[[Any], JointCommand]]


@dataclasses.dataclass(slots=True, kw_only=True)
class DesiredState:
    """The desired state xD = (q, qd) at one tick, per joint; qdd is the desired acceleration
    models use.

    ``/malc/desired``. ``t`` and ``qdd`` are not required: a message without them reads as NaN.
    """

    SCHEMA_NAME: ClassVar[str] = "malc.DesiredState"

    tick: int = schema_field(_TICK, "tick index in the trial")
    time_ns: int = schema_field(_NS, "actual time of the tick", unit="ns")
    t: float = schema_field(_SECONDS, "path time since the trial's start", unit="s",
                            required=False, default=math.nan)
    q: list[float | None] = schema_field(_ROW, "desired position per joint", unit="rad")
    qd: list[float | None] = schema_field(_ROW, "desired velocity per joint", unit="rad/s")
    qdd: list[float | None] | None = schema_field(
        _ROW, "desired acceleration per joint", unit="rad/s^2", required=False, default=None)

    encode: ClassVar[Callable[..., bytes]]
    decode: ClassVar[Callable[[Any], DesiredState]]


@dataclasses.dataclass(slots=True, kw_only=True)
class LoopTiming:
    """Timing of one tick of the fixed-rate loop, integer nanoseconds.

    ``/malc/timing``.
    """

    SCHEMA_NAME: ClassVar[str] = "malc.LoopTiming"

    tick: int = schema_field(_TICK, "tick index in the trial")
    scheduled_ns: int = schema_field(_NS, "deadline of the tick", unit="ns")
    actual_ns: int = schema_field(_NS, "time the tick ran", unit="ns")
    lateness_ns: int = schema_field(_NS, "actual_ns - scheduled_ns", unit="ns")
    overrun: bool = schema_field({"type": "boolean"},
                                 "late by more than one control period")

    encode: ClassVar[Callable[..., bytes]]
    decode: ClassVar[Callable[[Any], LoopTiming]]


@dataclasses.dataclass(slots=True, kw_only=True)
class Tracking:
    """Tracking error and torque limit per joint at one tick, for plots.

    ``/malc/tracking``: Foxglove's plots draw the error, and the torque against its limit. The
    reader does not need it (the error is ``qD - q`` of the other channels).
    """

    SCHEMA_NAME: ClassVar[str] = "malc.Tracking"

    tick: int = schema_field(_TICK, "tick index in the trial, from 0")
    time_ns: int = schema_field(_NS, "the tick's actual time", unit="ns")
    error: list[float | None] = schema_field(
        _ROW, "tracking error qD - q per joint (null: not finite)", unit="rad")
    tau_limit: list[float] = schema_field(_FINITE_ROW, "torque limit per joint", unit="N m")

    encode: ClassVar[Callable[..., bytes]]
    decode: ClassVar[Callable[[Any], Tracking]]


@dataclasses.dataclass(slots=True, kw_only=True)
class Phase:
    """What the arm is doing from this tick on: the trial, or a part of the stop after it.

    ``/malc/phase``: one message where the phase changes, before that tick's messages on the
    other channels (the first at tick 0, the trial). A trial that ends early is followed in its
    file by its stop (``runtime.control.stop``), tick by tick on the same channels, the ticks
    numbered on from the trial's: ``brake`` (the jerk-limited stop), ``hold`` (held until at
    rest), ``damped`` (the damped stop after a third signal, or a state not finite); ``stop``
    says whose stop it is: the trial's, or the run's last (``end``), after which the motors are
    released. Readers take every tick after a ``phase`` other than ``trial`` as the stop's.
    """

    SCHEMA_NAME: ClassVar[str] = "malc.Phase"

    tick: int = schema_field(_TICK, "the first tick of the phase, numbered on from the trial's")
    time_ns: int = schema_field(_NS, "actual time of that tick", unit="ns")
    phase: str = schema_field({"type": "string", "enum": list(PHASES)},
                              "trial, or the stop's brake, hold or damped part")
    stop: str | None = schema_field(
        {"type": ["string", "null"], "enum": ["trial", "end", None]},
        "whose stop: the trial's (trial), the run's last before the release (end); null in "
        "the trial")

    encode: ClassVar[Callable[..., bytes]]
    decode: ClassVar[Callable[[Any], Phase]]


#: Every record whose schema ships in runtime/logs/schemas, generated from the type.
RECORDS: tuple[type, ...] = (JointCommand, DesiredState, LoopTiming, Tracking, Phase,
                             TrialSummary)

for _record in (JointCommand, DesiredState, LoopTiming, Tracking, Phase):
    _record.encode = staticmethod(json_encoder(_record))
    _record.decode = staticmethod(json_decoder(_record))
del _record

SCHEMA_FOLDER = Path(__file__).parent / "schemas"


def generated_schemas() -> dict[str, str]:
    """File name -> text of every generated schema (``malc.JointCommand.json``, ...)."""
    return {f"{cls.SCHEMA_NAME}.json": schema_text(cls)  # type: ignore[attr-defined]
            for cls in RECORDS}


def write_schemas(folder: Path = SCHEMA_FOLDER, *, check: bool = False) -> list[str]:
    """Write every generated schema into ``folder`` (or, with ``check``, only compare); the
    names of the files that differed from their generated text."""
    stale = []
    for name, text in generated_schemas().items():
        path = folder / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            stale.append(name)
            if not check:
                path.write_text(text, encoding="utf-8")
    return stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m runtime.logs.records",
        description="Write the shipped malc.*.json schemas from the record types.")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 if a shipped file differs from its type")
    args = parser.parse_args(argv)
    stale = write_schemas(check=args.check)
    verb = "differs" if args.check else "written"
    for name in stale:
        print(f"{SCHEMA_FOLDER / name}: {verb}")
    if not stale:
        print(f"{len(RECORDS)} schemas in {SCHEMA_FOLDER} match their types")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
