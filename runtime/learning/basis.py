"""What a learned plan depends on, so that a plan is carried only to where it was learned.

A plan learned over many trials (``malc run --plans-from``, ``learning.plans_from``) is the
learner's answer for one arm, model, path, set of gains, rate and law: played anywhere else it
is a plan for another problem. ``plan_basis`` names each of these as data, ``basis_hash`` hashes
the whole, and ``basis_difference`` says, in one line, what differs between two:

- ``arm``: its name, joints, plane, gravity and locked joints, and the SHA-256 of its URDF;
- ``model``: the kind and what that kind uses (the two-link masses and length, or the model
  URDF's SHA-256, its scale and payload);
- ``task``: the desired path as the learner has it: the SHA-256 of its ``q``, ``qd`` and ``qdd``
  arrays, bit for bit, and its ticks;
- ``gains``: ``learning.kp`` and ``kd``;
- ``rate_hz``: the loop's rate;
- ``law``: the law and its parameters (S, the Arimoto gains, the Q-filter, the lead, the mac
  law's options).

Limits, tolerances, the guard's settings and the driver are not in it: the plan does not depend
on them (a carried plan is checked against the limits before it is played, as every plan is).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from drivers.urdf.files import UrdfError, is_packaged_urdf, resolve_urdf_path

if TYPE_CHECKING:
    from runtime.config import RunConfig
    from runtime.trial import DesiredPath

COMPONENTS = ("arm", "model", "task", "gains", "rate_hz", "law")
DIFFERS = {
    "arm": "the arm differs", "model": "the model differs",
    "task": "the task (its desired path) differs", "gains": "the gains (learning.kp, kd) differ",
    "rate_hz": "the rate (loop.rate_hz) differs", "law": "the law and its parameters differ",
}


def _file_digest(name: str) -> str:
    """The SHA-256 of a config's URDF (``two_link`` for the packaged arm, which its masses make)."""
    if is_packaged_urdf(name):
        return "two_link"
    try:
        return "sha256:" + hashlib.sha256(Path(resolve_urdf_path(name, "urdf")).read_bytes()
                                          ).hexdigest()
    except (UrdfError, OSError):
        return f"missing:{name}"


def path_digest(desired: DesiredPath) -> str:
    """The SHA-256 of a desired path's ``q``, ``qd``, ``qdd`` arrays (float64, C order)."""
    digest = hashlib.sha256()
    for array in (desired.q, desired.qd, desired.qdd):
        digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return "sha256:" + digest.hexdigest()


def plan_basis(config: RunConfig, desired: DesiredPath) -> dict[str, Any]:
    """What a plan learned under ``config`` on ``desired`` depends on (module docstring), as
    JSON values."""
    arm, model, learning = config.arm, config.model, config.learning
    if model.kind.startswith("two-link"):
        model_part: dict[str, Any] = {"kind": model.kind, "m1": model.m1, "m2": model.m2,
                                      "l": model.l}
    else:
        model_part = {"kind": model.kind, "urdf": _file_digest(model.urdf), "scale": model.scale,
                      "payload_kg": model.payload_kg, "payload_link": model.payload_link}
    return {
        "arm": {"name": arm.name, "joints": list(arm.joints), "plane": arm.plane,
                "gravity": list(arm.gravity_vector()), "locked": dict(arm.locked),
                "urdf": _file_digest(arm.urdf)},
        "model": model_part,
        "task": {"path": path_digest(desired), "ticks": desired.ticks},
        "gains": {"kp": list(learning.kp), "kd": list(learning.kd)},
        "rate_hz": config.loop.rate_hz,
        "law": {"law": learning.law, "s": list(learning.s), "gamma_p": list(learning.gamma_p),
                "gamma_d": list(learning.gamma_d), "filter_hz": learning.filter_hz,
                "lead_ticks": learning.lead_ticks, "learn_velocity": learning.learn_velocity,
                "start_response": learning.start_response,
                "project_null_space": learning.project_null_space},
    }


def basis_hash(basis: dict[str, Any]) -> str:
    """The SHA-256 of a basis, over its JSON with sorted keys."""
    return "sha256:" + hashlib.sha256(orjson.dumps(basis, option=orjson.OPT_SORT_KEYS)).hexdigest()


def basis_difference(there: dict[str, Any], here: dict[str, Any]) -> str | None:
    """What differs between the basis a plan was learned on (``there``) and this run's
    (``here``), in words (the first component and key that differ), or None."""
    for component in COMPONENTS:
        a, b = there.get(component), here.get(component)
        if a == b:
            continue
        what = DIFFERS[component]
        if isinstance(a, dict) and isinstance(b, dict):
            key = next(k for k in [*b, *a] if a.get(k) != b.get(k))
            if component == "task":
                return (f"{what}: its path is another ({a.get('ticks')} ticks there, "
                        f"{b.get('ticks')} here; the arrays' SHA-256 differ)")
            name = f"{component if component != 'gains' else 'learning'}.{key}"
            if component == "law":
                name = f"learning.{key}"
            if key == "urdf":
                return f"{what}: {name}'s file is another ({a.get(key)} there, " \
                       f"{b.get(key)} here)"
            return f"{what}: {name} is {_show(a.get(key))} there, {_show(b.get(key))} here"
        return f"{what}: {_show(a)} there, {_show(b)} here"
    return None


def _show(value: Any) -> str:
    return "absent" if value is None else orjson.dumps(value).decode()
