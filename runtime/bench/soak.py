"""``malc bench --soak``: the learning law over a long run, on every packaged arm and on plants
that differ from the model.

A daemon learns for days; a law that converges in ten trials and comes apart after fifty is
broken (``runtime/learning/LEARNING.md``, "Bounded for ever"). The soak runs each case as ``malc run
CONFIG --fast --forever --trials N --json`` in a process of its own (lockstep, so the numbers are
the law's and not the host's; logs and status off), two at a time on a 2-core machine, and reads
the trial summaries back:

- trials to 1 degree and to 0.1 degree (the first trial under each, on every joint);
- the worst error after ``SETTLED_AFTER`` trials (the acceptance's "after trial 12");
- the plan's peak feedforward against the torque limit, and how many trials saturated;
- the reference's largest distance from the desired path;
- rollbacks and fallbacks (``runtime.learning.guard``), and how the run ended (aborts).

Every case runs with position-sensor noise (``SOAK_NOISE_RAD``) and a slow load on every joint
the model does not know (``SOAK_DISTURBANCE`` of its torque limit, a sinusoid of
``SOAK_DISTURBANCE_PERIOD_S`` of simulated time: about 170 trials of the default arm per
period): a lockstep run without them ends on an exact fixed point, which proves little about
how the law holds a real arm for days. The cases: the packaged run configs, and the default arm
against plants its model does not describe: the arm's masses 30 % above and below Table I's
true values, joint friction, a 0.5 kg payload at the tip, and five times the noise. The
packaged 7-joint arms are cases too, and with a 1 kg payload their models do not know, run
only when named (``malc bench --soak --soak-case panda+1kg --soak-trials 300``): at a thousand
trials each would take hours.

A cycle of tasks (``iiwa-cycle``: pick, place, return) is counted per task, each in its own
trials: ``--soak-trials N`` is N trials of each task, N cycles; its row is its slowest task's
and its largest error, each task's row below it.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from runtime.config import PLAIN_TASK, RunConfig, load_config, packaged_configs

SETTLED_AFTER = 12
"""The worst error is taken over the trials after this one."""

DEFAULT_TRIALS = 1000

SOAK_NOISE_RAD = 2e-4
"""Standard deviation of every case's position-sensor noise, rad (an encoder of 15 bits or so)."""
QUIET_CASES: dict[str, dict[str, Any]] = {
    "paper-example-2": {"driver.sim.noise_rad": 2e-5, "driver.sim.disturbance": [0.0, 0.0]},
}
"""Cases with less noise than ``SOAK_NOISE_RAD`` and no slow load, and why: paper-example-2 is
open loop. Its settle asks 0.002 degrees (3.5e-5 rad) of the start state, which the settle's
mean of five readings cannot resolve through 2e-4 rad of noise (it would never start a trial).
And nothing in it resists a load: 1 % of the elbow's limit (0.18 N m) moves the arm tens of
degrees over a trial, and the load changes by about a degree's worth between trials, which a
law that learns from the last trial can only follow (measured: 0.5 degrees at trial 35, then
30 at trial 79 as the load rose, 13 rollbacks). What the soak asks of the law there is that
it stays bounded, not that feedforward alone rejects a disturbance."""
SOAK_DISTURBANCE = 0.01
"""Amplitude of every case's slow load on each joint, as a fraction of its torque limit."""
SOAK_DISTURBANCE_PERIOD_S = 600.0
"""Period of that load, simulated seconds."""


@dataclass(frozen=True)
class SoakCase:
    """One long run: a packaged config with changes, and what it stands for."""

    name: str
    description: str
    config: str = "default"
    changes: dict[str, Any] = field(default_factory=dict)
    plant_masses: tuple[float, float] | None = None  # the simulated two-link arm's, kg
    default: bool = True  # in the default set; False: run when asked for by name


def default_cases() -> list[SoakCase]:
    """The cases ``malc bench --soak`` runs unless cases are named: the two-link arm's."""
    return [case for case in soak_cases() if case.default]


def cases_named(names: list[str]) -> list[SoakCase]:
    """The cases called ``names``, in that order; an unknown name is ``BadInput``."""
    from runtime.errors import BadInput

    cases = {case.name: case for case in soak_cases()}
    unknown = [name for name in names if name not in cases]
    if unknown:
        raise BadInput(f"--soak-case: no case {unknown[0]!r} (cases: {', '.join(cases)})")
    return [cases[name] for name in dict.fromkeys(names)]


def soak_cases() -> list[SoakCase]:
    """The packaged run configs, then the default arm against plants unlike its model.

    The arms of more than two joints (``iiwa``, ``panda``, ``iiwa-circle``) are not in the
    default set: a 7-joint trial in lockstep takes seconds, not tenths, so their thousand
    trials would take an hour each; they run when named (``--soak-case``), with the trial
    count one asks for."""
    runs = [name for name in packaged_configs() if _is_run_config(name)]
    cases = []
    for name in runs:
        joints = load_config(name).joints
        small = joints <= 2
        what = f"packaged config {name!r}" + ("" if small else f" ({joints} joints)")
        changes = QUIET_CASES.get(name, {})
        if changes:
            what += (f", sensor noise {changes['driver.sim.noise_rad']:g} rad (its settle), no "
                     "slow load (open loop)")
        cases.append(SoakCase(name, what, config=name, changes=changes, default=small))
    cases += [
        SoakCase("masses+30%", "the arm's masses 30 % above Table I's (2.6 kg links)",
                 plant_masses=(2.6, 2.6)),
        SoakCase("masses-30%", "the arm's masses 30 % below Table I's (1.4 kg links)",
                 plant_masses=(1.4, 1.4)),
        SoakCase("friction", "joint friction: viscous 0.5 N m s/rad, Coulomb 0.3 N m",
                 changes={"driver.sim.friction": [0.5, 0.5], "driver.sim.coulomb": [0.3, 0.3]}),
        SoakCase("payload", "a 0.5 kg point payload at the tip",
                 changes={"driver.sim.payload_kg": 0.5}),
        SoakCase("noise", "position-sensor noise of 1e-3 rad, five times every case's",
                 changes={"driver.sim.noise_rad": 1e-3}),
        SoakCase("panda+1kg", "packaged 'panda' (7 joints) with 1 kg its model does not know",
                 config="panda", changes={"driver.sim.payload_kg": 1.0}, default=False),
        SoakCase("iiwa+1kg", "packaged 'iiwa' (7 joints) with 1 kg its model does not know",
                 config="iiwa", changes={"driver.sim.payload_kg": 1.0}, default=False),
    ]
    return cases


def _is_run_config(name: str) -> bool:
    from runtime.paper.condition import linear_plant_data

    return linear_plant_data(name) is None


def case_config(case: SoakCase, folder: Path) -> RunConfig:
    """The case's run configuration: lockstep, no logs, no status, the changes applied."""
    base = load_config(case.config)
    changes: dict[str, Any] = {
        "loop.clock": "lockstep", "logs.enabled": False, "status.enabled": False,
        "learning.deadband": 0.0,  # the law learns on every trial: the bound must be its own
        "driver.sim.noise_rad": SOAK_NOISE_RAD,
        "driver.sim.disturbance": [SOAK_DISTURBANCE * x for x in base.arm.limits.torque],
        "driver.sim.disturbance_period_s": SOAK_DISTURBANCE_PERIOD_S,
    }
    changes.update(case.changes)
    if case.plant_masses is not None:
        from drivers.urdf.pybullet_tools import two_link_urdf_text

        urdf = folder / f"{case.name}.urdf"
        urdf.write_text(two_link_urdf_text(*case.plant_masses, 0.5), encoding="utf-8")
        changes["driver.sim.urdf"] = str(urdf)
    return base.replace(**changes)


def run_case(case: SoakCase, trials: int, folder: Path) -> dict[str, Any]:
    """Run one case in its own process and summarise its trials."""
    config = case_config(case, folder)
    path = folder / f"{case.name}.toml"
    path.write_text(config.to_toml(), encoding="utf-8")
    command = [sys.executable, "-I", "-m", "runtime", "run", str(path), "--fast", "--forever",
               "--trials", str(trials), "--json"]
    done = subprocess.run(command, capture_output=True, text=True, cwd=folder, check=False)
    lines = [orjson.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    summaries = [line for line in lines if "trial" in line and "max_error" in line]
    final = next((line for line in reversed(lines) if "exit_code" in line), None)
    result = summarise(summaries, list(config.arm.limits.torque))
    result.update(
        case=case.name,
        description=case.description,
        exit_code=done.returncode,
        reason=None if final is None else final.get("reason"),
        error=None if final is not None else (done.stderr.strip().splitlines() or ["?"])[-1],
    )
    return result


def summarise(summaries: list[dict[str, Any]], torque_limit: list[float]) -> dict[str, Any]:
    """The soak's figures from a run's trial summaries (module docstring). A cycle of tasks is
    counted per task, in each task's own trials (``task_trial``): its figures under ``tasks``,
    and the case's the worst of them (the slowest task to converge, the largest error)."""
    by_task: dict[str, list[dict[str, Any]]] = {}
    for s in summaries:
        by_task.setdefault(s.get("task", PLAIN_TASK), []).append(s)
    if len(by_task) <= 1:
        return _figures(summaries, torque_limit)
    tasks = {name: _figures(own, torque_limit) for name, own in by_task.items()}
    figures = list(tasks.values())

    def slowest(key: str) -> int | None:
        counts = [f[key] for f in figures]
        return None if None in counts else max(counts)

    def largest(key: str) -> float | None:
        values = [f[key] for f in figures if f[key] is not None]
        return max(values) if values else None

    return {
        "trials": len(summaries),
        "trials_to_1deg": slowest("trials_to_1deg"),
        "trials_to_0.1deg": slowest("trials_to_0.1deg"),
        "worst_after_deg": largest("worst_after_deg"),
        "last_deg": largest("last_deg"),
        "peak_feedforward_of_limit": largest("peak_feedforward_of_limit"),
        "saturated_trials": sum(f["saturated_trials"] for f in figures),
        "max_drift_deg": largest("max_drift_deg"),
        "rollbacks": sum(f["rollbacks"] for f in figures),
        "fallbacks": sum(f["fallbacks"] for f in figures),
        "aborted": any(f["aborted"] for f in figures),
        "tasks": tasks,
    }


def _figures(summaries: list[dict[str, Any]], torque_limit: list[float]) -> dict[str, Any]:
    """One task's figures, its trials counted as its own (``task_trial``; for a plain
    ``[task]``, ``trial``)."""
    worst = [max(s["max_error"]) for s in summaries]

    def first_under(degrees: float) -> int | None:
        limit = math.radians(degrees)
        return next((s.get("task_trial", s["trial"])
                     for s, w in zip(summaries, worst, strict=True) if w < limit), None)

    settled = worst[SETTLED_AFTER + 1 :]
    feedforward = [max(f / t for f, t in zip(s["peak_feedforward"], torque_limit, strict=True))
                   for s in summaries if s.get("peak_feedforward")]
    return {
        "trials": len(summaries),
        "trials_to_1deg": first_under(1.0),
        "trials_to_0.1deg": first_under(0.1),
        "worst_after_deg": math.degrees(max(settled)) if settled else None,
        "last_deg": math.degrees(worst[-1]) if worst else None,
        "peak_feedforward_of_limit": max(feedforward) if feedforward else None,
        "saturated_trials": sum(1 for s in summaries if s.get("saturated")),
        "max_drift_deg": max((math.degrees(max(s.get("reference_drift", [0.0])))
                              for s in summaries), default=None),
        "rollbacks": sum(1 for s in summaries if s.get("plan_source") == "rollback"),
        "fallbacks": sum(1 for s in summaries if s.get("plan_source") == "fallback"),
        "aborted": any(s.get("aborted") for s in summaries),
    }


def soak(
    trials: int = DEFAULT_TRIALS,
    cases: list[SoakCase] | None = None,
    workers: int | None = None,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every case (``default_cases()`` by default), ``workers`` at a time (the CPU
    count)."""
    cases = default_cases() if cases is None else cases
    workers = workers or os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="malc-soak-") as tmp:
        folder = Path(tmp)

        def one(case: SoakCase) -> dict[str, Any]:
            result = run_case(case, trials, folder)
            if on_result is not None:
                on_result(result)
            return result

        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(one, cases))


def meets_acceptance(result: dict[str, Any]) -> bool:
    """No abort, and every trial after ``SETTLED_AFTER`` under 0.1 degree on every joint."""
    worst = result["worst_after_deg"]
    return (not result["aborted"] and result["exit_code"] == 0 and worst is not None
            and worst < 0.1)


def format_soak(results: list[dict[str, Any]]) -> str:
    """The soak as a table, one row per case."""

    def cell(value: Any, fmt: str = "{}") -> str:
        return "-" if value is None else fmt.format(value)

    head = (f"{'case':<16}{'trials':>7}{'to 1 deg':>9}{'to 0.1':>8}{'worst after 12':>15}"
            f"{'last':>8}{'peak ff/limit':>14}{'sat.':>6}{'drift':>8}{'roll/fall':>10}  end")
    def row(name: str, r: dict[str, Any], end: str) -> str:
        return (
            f"{name:<16}{r['trials']:>7}{cell(r['trials_to_1deg']):>9}"
            f"{cell(r['trials_to_0.1deg']):>8}{cell(r['worst_after_deg'], '{:.4f}'):>15}"
            f"{cell(r['last_deg'], '{:.4f}'):>8}"
            f"{cell(r['peak_feedforward_of_limit'], '{:.2f}'):>14}"
            f"{r['saturated_trials']:>6}{cell(r['max_drift_deg'], '{:.2f}'):>8}"
            f"{r['rollbacks']:>5}/{r['fallbacks']:<4}  {end}"
        )

    lines = [head]
    for r in results:
        end = "ok" if r["exit_code"] == 0 else f"exit {r['exit_code']}: {r['reason'] or r['error']}"
        lines.append(row(r["case"], r, end))
        for name, task in r.get("tasks", {}).items():  # a cycle: each task's own trials
            lines.append(row(f"  {name}", task, "task"))
    lines.append("  errors in degrees (max |e| over the joints); peak ff/limit: the plan's largest "
                 "feedforward over the joint's torque limit; drift: the reference's largest "
                 "distance from the desired path, deg; a cycle's tasks below it, trials counted "
                 "in each task's own")
    return "\n".join(lines)
