"""The channels of a trial file (DESIGN.md, Logs): topics, schema names, and the schemas' text.

Every message is JSON (``message_encoding = "json"``) described by a JSON Schema
(``schema encoding = "jsonschema"``) shipped in ``runtime/logs/schemas``, so Foxglove and the
``mcap`` tools read the files as they are. Times are integer nanoseconds. What each message
holds: ``runtime.logs.messages``; malc's own (``malc.*``) are typed records
(``runtime.logs.records``) whose schema files are generated from the types.

``foxglove.*`` schemas are Foxglove's own published JSON Schemas, byte for byte (their source
and SHA-256 are in ``FOXGLOVE_SCHEMAS``); Foxglove recognises the messages by those names.
``/robot_description`` uses ``std_msgs/String``, the schema name Foxglove's URDF layer reads a
URDF from a topic by (ROS's ``string data``, as a JSON Schema).
"""

from __future__ import annotations

from functools import cache
from importlib import resources

JOINT_STATES = "/joint_states"
COMMAND = "/malc/command"
DESIRED = "/malc/desired"
TIMING = "/malc/timing"
TRIAL = "/malc/trial"
TRACKING = "/malc/tracking"
PHASE = "/malc/phase"
TF = "/tf"
ROBOT_DESCRIPTION = "/robot_description"

#: topic -> schema name
SCHEMA_NAMES: dict[str, str] = {
    JOINT_STATES: "foxglove.JointStates",
    COMMAND: "malc.JointCommand",
    DESIRED: "malc.DesiredState",
    TIMING: "malc.LoopTiming",
    TRIAL: "malc.TrialSummary",
    TRACKING: "malc.Tracking",
    PHASE: "malc.Phase",
    TF: "foxglove.FrameTransforms",
    ROBOT_DESCRIPTION: "std_msgs/String",
}

#: The per-tick channels a Record is rebuilt from, in the order the writer emits them.
PER_TICK = (JOINT_STATES, COMMAND, DESIRED, TIMING)
#: Every channel with one message per tick (``/tf`` is decimated: ``runtime.logs.messages``).
EVERY_TICK = (*PER_TICK, TRACKING)
#: Channels for Foxglove's 3D panel, present when the arm's URDF describes it.
ROBOT_CHANNELS = (ROBOT_DESCRIPTION, TF)

#: Foxglove's published JSON Schemas shipped here, verbatim: schema name -> SHA-256 of the file.
#: Source: the npm package ``@foxglove/schemas`` 2.1.0 (``dist/jsonschema``, each object as
#: ``JSON.stringify(schema, null, 2)`` plus a newline), identical to ``schemas/jsonschema/`` of
#: the foxglove-sdk repository (github.com/foxglove/foxglove-sdk, commit ca8a1ced7).
FOXGLOVE_SCHEMAS: dict[str, str] = {
    "foxglove.JointStates": "70a3edfcadfe651b04d9cde9f24b3b72fc5b430c8d5503f600501806b6fe41b2",
    "foxglove.FrameTransforms":
        "95a598789fd7e5a588448cd527fce6a90830a64613ed0daa514a954f7c597099",
}

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

#: Name of the metadata record holding the trial's learning parameters (the caller's dict).
METADATA_TRIAL = "malc.trial"
#: Name of the metadata record describing the file's layout (ticks, joints, period).
METADATA_LAYOUT = "malc.layout"
#: Name of the metadata record naming the URDF the file carries (path, SHA-256, frames).
METADATA_ROBOT = "malc.robot"
#: Name of the metadata record of the stop after an aborted or interrupted trial: how the arm
#: was braked and released after the trial's last tick (values are JSON text).
METADATA_BRAKE = "malc.brake"
#: Name of the metadata record of the run's last stop, when it follows the trial's stop in the
#: same file (the trial ended the run): how the arm was when the motors were released.
METADATA_RELEASE = "malc.release"

#: Largest decompressed chunk a trial file may have: ``runtime.logs.reader`` refuses a larger one
#: (malc writes 256 KiB chunks; a message larger than that gets a chunk of its own size).
MAX_CHUNK_BYTES = 16 * 1024 * 1024
#: Largest ``/robot_description`` message a trial file carries, so that its chunk (the message,
#: the schemas and less than one chunk of ticks besides) stays readable within MAX_CHUNK_BYTES.
#: A URDF whose embedded meshes make it larger is left out of the files (one line on stderr).
MAX_ROBOT_DESCRIPTION_BYTES = MAX_CHUNK_BYTES - 1024 * 1024

#: Log files: finished, still being written (or left by a killed run), kept after a resume.
FINISHED_SUFFIX = ".mcap"
PART_SUFFIX = ".mcap.part"
INTERRUPTED_SUFFIX = ".interrupted.mcap"


def trial_filename(trial: int, suffix: str = FINISHED_SUFFIX) -> str:
    return f"trial-{trial:04d}{suffix}"


@cache
def schema_text(schema_name: str) -> bytes:
    """The JSON Schema of ``schema_name`` as shipped in the package (bytes, UTF-8).

    The file is named after the schema, ``/`` written as ``.`` (``std_msgs.String.json``).
    """
    filename = schema_name.replace("/", ".") + ".json"
    return (resources.files("runtime.logs.schemas") / filename).read_bytes()
