"""The ``telemetry`` key's message as a type: what the publisher sends and the monitor reads.

One sample of a running trial's latest row (``runtime.status.publisher.TelemetrySampler``),
with the trial's running figures so far. Its fields carry their JSON Schema as the log records'
do (``runtime.schema``; ``json_schema(Telemetry)``, title ``malc.Telemetry``): the publisher
encodes exactly these fields, the monitor decodes them, and the tests validate what a real
Zenoh subscriber receives against that schema. Zenoh carries no schema, so none is shipped as
a file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

from runtime.schema import json_decoder, json_encoder, schema_field

_COUNT: dict[str, Any] = {"type": "integer", "minimum": 0}
_ROW: dict[str, Any] = {"type": "array", "items": {"type": ["number", "null"]}}


@dataclasses.dataclass(slots=True, kw_only=True)
class Telemetry:
    """A sample of a running trial: its latest row, per joint in the arm's joint order, and
    its running maximum error, overruns and lateness so far.

    Sent about ``status.telemetry_hz`` times a second while a trial runs.
    """

    SCHEMA_NAME: ClassVar[str] = "malc.Telemetry"

    arm: str = schema_field({"type": "string"}, "arm.name of the configuration")
    trial: int = schema_field(_COUNT, "trial index")
    task: str = schema_field({"type": "string"}, "the task the trial plays (its cycle's name; "
                             "absent from malc 0.2)", required=False, default="")
    tick: int = schema_field(_COUNT, "the latest tick played, from 0")
    ticks: int = schema_field(_COUNT, "ticks in the trial")
    t: float = schema_field({"type": "number"}, "plan time of the tick", unit="s")
    time_ns: int = schema_field({"type": "integer"}, "wall clock when the sample was taken",
                                unit="ns")
    q: list[float | None] = schema_field(_ROW, "measured position per joint", unit="rad")
    qd: list[float | None] = schema_field(_ROW, "measured velocity per joint", unit="rad/s")
    tau: list[float | None] = schema_field(_ROW, "measured torque per joint", unit="N m")
    q_desired: list[float | None] = schema_field(_ROW, "desired position per joint",
                                                 unit="rad")
    error: list[float | None] = schema_field(_ROW, "tracking error qD - q per joint",
                                             unit="rad")
    max_error: list[float | None] = schema_field(
        _ROW, "largest |qD - q| per joint over the trial so far", unit="rad")
    overruns: int = schema_field(_COUNT, "ticks more than one control period late so far")
    lateness_max_ns: int = schema_field({"type": "integer"},
                                        "largest lateness of a tick so far", unit="ns")

    encode: ClassVar[Callable[..., bytes]]
    decode: ClassVar[Callable[[Any], Telemetry]]


Telemetry.encode = staticmethod(json_encoder(Telemetry))
Telemetry.decode = staticmethod(json_decoder(Telemetry))
