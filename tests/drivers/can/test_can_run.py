"""``malc run`` through the mit-can driver against the in-process emulator (hardware in the loop).

Each run is its own process (``python -m runtime run``), so python-can's virtual bus of one run
never meets another's.
"""

from __future__ import annotations

import re
import uuid
from pathlib import Path

import numpy as np
import orjson
import pytest

from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop
from runtime.learning import make_learner
from runtime.paths import desired_path
from runtime.trial import Record
from tests.helpers.can_runs import can_config, malc_run


def test_quantised_can_path_follows_the_sim_driver() -> None:
    """One plan, lockstep, through the sim driver and through CAN: what 12-bit costs.

    The first plan of the default task (the arm sags under gravity) is played through the
    PyBullet arm directly and through codec, bus and emulator with the same arm behind them.
    The difference is the protocol's quantisation: feedforward torque in counts of 0.032 N m
    (AK10-9) and 0.0088 N m (AK80-9), truncated; set-points in counts of 0.38 mrad and
    0.024 rad/s. Over a whole trial it stays about 0.1 deg, far inside the 1 deg tolerance.
    """
    cfg = load_config("can-emulated").replace(
        **{"driver.mit_can.channel": f"test-run-{uuid.uuid4().hex}"}
    )
    desired = desired_path(cfg)
    plan = make_learner(cfg, desired).first_plan()
    records = {}
    for name in ("sim", "mit-can"):
        driver = build_driver(cfg.replace(**{"driver.name": name}))
        with driver:
            driver.enable()
            if name == "mit-can":
                # Enabling took two bus ticks with the motors off: start where the sim starts
                # (the first reading still shows the 2 ms sag, about 0.002 deg).
                driver.emulator.set_state([0.0, 0.0])
            records[name] = Loop(driver, LockstepClock(), 1_000_000).play(
                Record.allocate(plan, desired)
            )
            assert records[name].complete
    gap = np.degrees(np.abs(records["sim"].q - records["mit-can"].q).max(axis=0))
    assert np.all(gap < 0.3), gap
    assert np.all(gap > 0.0)  # quantisation is real: the paths are not identical


def test_default_gains_are_beyond_what_the_protocol_can_send(tmp_path: Path) -> None:
    code, lines, err = malc_run(tmp_path, "--driver", "mit-can", "--fast")
    assert code == 2
    # Every key at once, the motor model of each, why, and where to start from instead.
    assert err.strip().splitlines() == [
        "malc: error: learning.kd[0]: 30 exceeds the range of motor AK10-9 (0..5), "
        "learning.kd[1]: 10 exceeds the range of motor AK80-9 (0..5), "
        "reset.kd[0]: 30 exceeds the range of motor AK10-9 (0..5), "
        "reset.kd[1]: 10 exceeds the range of motor AK80-9 (0..5); "
        "the protocol cannot send it (the motor models are driver.mit_can.models); "
        "lower them, or start from a config made for these motors: "
        "malc config can-emulated > my-can.toml"
    ]
    assert not (tmp_path / "logs").exists()


def test_silent_motor_aborts_with_exit_3_naming_it(tmp_path: Path) -> None:
    config = can_config(tmp_path, "[driver.mit_can.faults]\nsilent = [2]\n")
    code, lines, err = malc_run(tmp_path, str(config))
    assert code == 3
    assert re.search(r"motor 2 \(id 0x002\) on malc-emulator:\S+ does not answer", err), err
    assert "Traceback" not in err
    assert lines[-1]["exit_code"] == 3 and lines[-1]["trials"] == 0


def test_motor_error_code_aborts_with_the_reason(tmp_path: Path) -> None:
    config = can_config(tmp_path, "[driver.mit_can.faults]\nerror_motor = 2\nerror_after = 30\n")
    code, _, err = malc_run(tmp_path, str(config), "--driver", "mit-can", json=False)
    assert code == 3
    assert re.search(r"mit-can: motor 2 on malc-emulator:\S+: over-current", err), err


def test_motor_error_during_a_trial_is_logged_with_its_reason(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    # Lockstep is deterministic: 7000 plant ticks (enable, reset move, settle) land the fault
    # inside trial 0 with the sequencer of this writing. If its reset timing changes, the
    # fault may land in a reset instead, whose reason goes to stderr and not to a trial log.
    config = can_config(tmp_path, "[driver.mit_can.faults]\nerror_motor = 2\nerror_after = 7000\n")
    code, lines, err = malc_run(tmp_path, str(config))
    assert code == 3
    aborted = [t for t in lines[:-1] if t["aborted"]]
    assert aborted, f"the fault did not land in a trial: {err}"
    (summary,) = aborted
    assert re.search(r"mit-can: motor 2 on malc-emulator:\S+: over-current$",
                     summary["abort_reason"])
    log = Path(lines[-1]["log_dir"]) / f"trial-{summary['trial']:04d}.mcap"
    with log.open("rb") as f:
        logged = [
            orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/malc/trial"])
        ]
    assert [t["abort_reason"] for t in logged] == [summary["abort_reason"]]


@pytest.mark.parametrize("drop", [0.0, 0.05])
def test_run_converges_through_the_emulated_motors(tmp_path: Path, drop: float) -> None:
    """The default task learned through codec, virtual bus and emulated motors, lockstep."""
    config = can_config(tmp_path, f"[driver.mit_can.faults]\ndrop = {drop}\nseed = 3\n")
    code, lines, err = malc_run(tmp_path, str(config))
    assert code == 0, err
    trials, run = lines[:-1], lines[-1]
    assert run["converged"] and trials[-1]["converged"]
    assert max(trials[-1]["max_error"]) <= np.radians(1.0)
    # Like the sim driver on this config (10 trials): the 12-bit path costs nothing visible.
    assert len(trials) <= 12
    assert max(trials[-1]["max_error"]) < 0.5 * max(trials[0]["max_error"])
    missed = sum(t["missed_replies"] for t in trials)
    if drop:
        # About 5 % of 2 replies x 1001 ticks per trial, counted and survived.
        assert missed >= 0.03 * 2 * 1001 * len(trials)
    else:
        assert missed == 0
