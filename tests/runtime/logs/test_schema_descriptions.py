"""The malc.* JSON schemas say what each field is and its unit, where a user reading a log or
``malc run --json`` looks."""

from __future__ import annotations

import json
from importlib import resources

import pytest

UNITS = ("rad", "rad/s", "rad/s^2", "N m", "N m/rad", "N m s/rad", "ns", "s")
SCHEMAS = sorted(p.name for p in (resources.files("runtime.logs") / "schemas").iterdir()
                 if p.name.startswith("malc.") and p.name.endswith(".json"))


def test_there_are_malc_schemas():
    expected = {"DesiredState", "JointCommand", "LoopTiming", "Tracking", "TrialSummary"}
    assert {f"malc.{name}.json" for name in expected} <= set(SCHEMAS)


@pytest.mark.parametrize("name", SCHEMAS)
def test_every_field_has_a_description_and_every_quantity_its_unit(name):
    schema = json.loads((resources.files("runtime.logs") / "schemas" / name).read_text())
    for key, prop in schema["properties"].items():
        description = prop.get("description", "")
        assert description, f"{name}: {key} has no description"
        numbers = prop.get("type") == "number" or (
            prop.get("type") == "array" and "number" in str(prop["items"].get("type")))
        if key.endswith("_ns"):
            assert description.endswith("ns"), (name, key, description)
        elif numbers:
            assert description.endswith(UNITS), (name, key, description)


def test_the_shipped_trial_summary_schema_is_the_one_generated_from_the_type():
    from runtime.trial import TrialSummary

    shipped = (resources.files("runtime.logs") / "schemas" / "malc.TrialSummary.json").read_text()
    assert shipped == TrialSummary.schema_text()


def test_a_trial_summary_validates_against_its_schema_with_and_without_its_optional_fields():
    from jsonschema import Draft202012Validator

    from runtime.bench.suite import bench_config, hold_trial
    from runtime.trial import ABSENT, Record, TrialSummary

    plan, desired = hold_trial(bench_config(), 0.01)
    record = Record.allocate(plan, desired)
    record.progress[0] = plan.ticks
    summary = TrialSummary.of(record, run_id="r", arm="arm1", trial=0, law="mac", tolerance=0.1)
    validator = Draft202012Validator(TrialSummary.json_schema())
    plain = summary.to_dict()
    validator.validate(plain)
    assert "interrupted" not in plain and "plan_source" not in plain
    assert summary.plan_from_trial is ABSENT
    summary.interrupted = True
    summary.plan_source, summary.plan_from_trial = "first", None  # null: the first plan's
    full = summary.to_dict()
    validator.validate(full)
    assert full["plan_from_trial"] is None and full["interrupted"] is True
    summary.plan_source = "made up"
    assert not validator.is_valid(summary.to_dict())


def _records():
    from runtime.logs.records import RECORDS

    return RECORDS


@pytest.mark.parametrize("record", _records(), ids=lambda cls: cls.SCHEMA_NAME)
def test_every_shipped_malc_schema_is_the_text_generated_from_its_record_type(record):
    from runtime.schema import schema_text

    path = resources.files("runtime.logs") / "schemas" / f"{record.SCHEMA_NAME}.json"
    assert path.read_text(encoding="utf-8") == schema_text(record), (
        f"{path.name} differs from {record.__name__}: run python -m runtime.logs.records")


def test_every_malc_schema_file_has_a_record_type_and_every_channel_its_record():
    from runtime.logs import channels as ch
    from runtime.logs.records import RECORDS

    assert {f"{cls.SCHEMA_NAME}.json" for cls in RECORDS} == set(SCHEMAS)
    malc_channels = {name for name in ch.SCHEMA_NAMES.values() if name.startswith("malc.")}
    assert malc_channels == {cls.SCHEMA_NAME for cls in RECORDS}


def test_the_regenerating_command_checks_and_rewrites_a_stale_schema(tmp_path):
    import subprocess
    import sys

    from runtime.logs.records import generated_schemas, write_schemas

    check = subprocess.run([sys.executable, "-m", "runtime.logs.records", "--check"],
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "match their types" in check.stdout
    texts = generated_schemas()
    for name, text in texts.items():
        (tmp_path / name).write_text(text)
    stale = tmp_path / "malc.LoopTiming.json"
    stale.write_text(texts["malc.LoopTiming.json"].replace("deadline of the tick", "deadline"))
    assert write_schemas(tmp_path, check=True) == ["malc.LoopTiming.json"]
    assert "deadline of the tick" not in stale.read_text(), "--check writes nothing"
    assert write_schemas(tmp_path) == ["malc.LoopTiming.json"]
    assert stale.read_text() == texts["malc.LoopTiming.json"]
    assert write_schemas(tmp_path, check=True) == []


def test_a_record_encodes_exactly_its_fields_and_decodes_them_back():
    import math

    import orjson

    from runtime.logs.records import DesiredState, JointCommand, LoopTiming

    message = JointCommand.encode(tick=3, time_ns=7, t=0.003, q_ref=[0.1, math.nan],
                                  qd_ref=[0.0, 1.5], kp=[200.0, 60.0], kd=[30.0, 10.0],
                                  tau_ff=[-1.25, 2.0])
    decoded = orjson.loads(message)
    assert list(decoded) == ["tick", "time_ns", "t", "q_ref", "qd_ref", "kp", "kd", "tau_ff"]
    assert decoded["q_ref"] == [0.1, None], "a non-finite value is JSON null"
    command = JointCommand.decode(decoded)
    assert (command.tick, command.t, command.kp) == (3, 0.003, [200.0, 60.0])
    with pytest.raises(TypeError):
        JointCommand.encode(tick=3, time_ns=7, t=0.0, q_ref=[], qd_ref=[], kp=[], kd=[])
    with pytest.raises(TypeError):
        LoopTiming.encode(tick=0, scheduled_ns=0, actual_ns=0, lateness_ns=0, overrun=False,
                          late=True)
    # Files of malc before 0.1 have no t and no qdd: not required, read as NaN and None.
    old = DesiredState.decode({"tick": 0, "time_ns": 1, "q": [0.0], "qd": [0.0]})
    assert math.isnan(old.t) and old.qdd is None
    with pytest.raises(ValueError, match="malc.LoopTiming message without 'overrun'"):
        LoopTiming.decode({"tick": 0, "scheduled_ns": 0, "actual_ns": 0, "lateness_ns": 0})


def test_the_generated_schema_follows_the_type_a_field_added_to_it_and_its_unit():
    """The generator, not a hand-kept copy: a field added to a record is in its schema, with
    its description and unit, and required unless said otherwise."""
    import dataclasses

    from runtime.logs.records import LoopTiming
    from runtime.schema import json_schema, schema_field

    @dataclasses.dataclass(slots=True, kw_only=True)
    class Wider(LoopTiming):
        """Timing with the driver's share.

        More text, not in the schema.
        """

        driver_ns: int = schema_field({"type": "integer"}, "time in the driver", unit="ns")

    Wider.SCHEMA_NAME = "malc.Wider"
    schema = json_schema(Wider)
    assert schema["title"] == "malc.Wider"
    assert schema["description"] == "Timing with the driver's share"
    assert schema["properties"]["driver_ns"] == {"type": "integer",
                                                 "description": "time in the driver, ns"}
    assert schema["required"][-1] == "driver_ns"
    assert list(schema["properties"])[:-1] == list(json_schema(LoopTiming)["properties"])
