"""runtime/BRINGUP.md, the bring-up of a user's own arm, run as printed.

Every command of the guide runs in one shell, in order, in an empty folder holding only
``.venv``, as on a fresh clone after the README's set-up. That ``.venv`` is the installed
environment, except that its ``malc`` takes 6 s longer to start a daemon: the host a newcomer
may have, loaded, where the monitor step must still see the daemon.

A block of the guide that begins ``# needs the bus`` or ``# needs root`` is for the arm's
computer. Of those, a block of ``malc`` commands only is run here too: where the bus is not up
it must stop as the guide says, exit 2 with the checks to try, before anything is made. The
others (``sudo``, can-utils) are checked for their shell syntax, and every ``malc`` command in
them is parsed by malc's own parser. The service unit the guide writes is read back as systemd
would read its keys, and its ``ExecStart`` is a malc command line that parses.
"""

from __future__ import annotations

import configparser
import re
import shlex
import subprocess
import tomllib
import warnings

import pytest

from runtime.cli import build_parser
from runtime.errors import EXIT_SAFETY
from tests.helpers.guides import (
    PortsTaken,
    marked_script,
    outputs,
    run_in_shell,
    slow_venv,
    steps,
)
from tests.helpers.malc import ROOT, run_malc

GUIDE = (ROOT / "runtime/BRINGUP.md").read_text()
README = (ROOT / "README.md").read_text()
HOST_STALLS = "overrun budget exceeded"
ON_THE_ARM = ("needs the bus", "needs root")


def malc_commands(command: str) -> list[list[str]]:
    """The ``malc ...`` command lines inside a shell command (split at ``&&``, ``;``, ``|``)."""
    found = []
    for part in re.split(r"&&|;|\|", command):
        words = shlex.split(part.strip().split(">")[0], comments=True)
        if words and words[0] == "malc":
            found.append(words[1:])
    return found


def test_the_guide_goes_from_the_urdf_to_the_service_in_the_order_of_a_bring_up():
    headings = re.findall(r"^### \d+\. (.+)$", GUIDE, re.M)
    assert headings == [
        "The URDF and its joints", "The simulated arm learns", "Your motors, emulated",
        "A daemon, rehearsed", "The buses up", "The real motors in the config",
        "Ids, models, directions and zero offsets", "A first trial, with low gains",
        "The daemon and its service unit"]
    commands = [s.command for s in steps(GUIDE)]
    assert commands[0] == ". .venv/bin/activate"
    assert "malc check my-arm/arm.toml --limits" in commands
    assert "malc run my-arm/real.toml --trials 1" in commands
    assert "](runtime/BRINGUP.md)" in README, "the README links the guide"


def test_every_command_of_the_guide_as_printed(tmp_path):
    slow_venv(tmp_path, delay_s=6.0)
    runnable = [s for s in steps(GUIDE) if not s.flag.startswith(ON_THE_ARM) or all(
        line.startswith("malc ") for line in s.command.splitlines())]
    elsewhere = [s for s in steps(GUIDE) if s not in runnable]
    script = marked_script([s.command for s in runnable])
    try:
        output = run_in_shell(script, tmp_path, ports=(7447,), timeout=1800)
    except PortsTaken as exc:
        pytest.skip(str(exc))
    (tmp_path / "bringup.log").write_text(output)
    failures = []
    for step, (code, shown) in zip(runnable, outputs(output, [s.command for s in runnable]),
                                   strict=True):
        if code is None:
            failures.append(f"the guide stopped before {step.command!r}:\n{output[-3000:]}")
            break
        if "Traceback" in shown:
            failures.append(f"{step.command!r} printed a traceback:\n{shown}")
        elif step.flag.startswith(ON_THE_ARM):
            # Here the bus is not up: it must stop as the guide says, before anything is made.
            if not (code == 0 or (code == 2 and "cannot open CAN bus socketcan:can0" in shown)):
                failures.append(f"{step.command!r} exited {code}:\n{shown}")
        elif code == EXIT_SAFETY and step.expected == 0 and HOST_STALLS in shown:
            warnings.warn(f"{step.command!r}: the host's stalls aborted a real-time run",
                          stacklevel=1)
        elif code != step.expected:
            failures.append(f"{step.command!r} exited {code}, not {step.expected}:\n{shown}")
    assert not failures, "\n\n".join(failures)

    # What the steps made is what the guide says they make.
    arm = tmp_path / "my-arm"
    assert (arm / "urdf" / "model.urdf").is_file()
    for name in ("arm.toml", "can.toml", "real.toml"):
        tomllib.loads((arm / name).read_text())
    assert {p.name for p in (arm / "fig").iterdir()} >= {"tracking_error.png", "torque.png",
                                                         "error_per_trial.png"}
    assert "verify: ok" in output
    assert re.search(r"^my-arm\s+\S+", output, re.M), "the monitor showed the daemon's row"
    for bus in ("bus1.dbc", "bus2.dbc"):
        assert "BO_ " in (arm / bus).read_text()
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # systemd's keys are case-sensitive
    unit.read_string((arm / "malc-my-arm.service").read_text())
    start = shlex.split(unit["Service"]["ExecStart"])
    assert start[0] == str(tmp_path / ".venv" / "bin" / "malc")
    assert (tmp_path / ".venv" / "bin" / "malc").is_file()
    args = build_parser().parse_args(start[1:])
    assert args.command == "run" and args.forever and args.json
    assert args.config == "/etc/malc/my-arm/real.toml"
    assert unit["Service"]["KillSignal"] == "SIGTERM"
    assert unit["Service"]["SuccessExitStatus"] == "130"

    # The steps for the arm's computer that cannot run here: their shell is well formed and
    # every malc command in them is one malc takes.
    for step in elsewhere:
        syntax = subprocess.run(["bash", "-n"], input=step.command, text=True,
                                capture_output=True)
        assert syntax.returncode == 0, (step.command, syntax.stderr)
        for words in malc_commands(step.command):
            build_parser().parse_args(words)


def test_the_first_trials_config_runs_on_the_emulated_motors(tmp_path):
    """Step 6's config with step 3's emulator: the low gains and slow motion of a first trial
    on real motors track (no limit hit) on the same motors emulated."""
    heredoc = re.search(r"    cat > my-arm/real.toml <<'EOF'\n(.*?)\n    EOF\n", GUIDE, re.S)
    assert heredoc
    text = "\n".join(line[4:] for line in heredoc.group(1).splitlines())
    text = re.sub(r'^(interface|channel) = "[^"]*"\n', "", text, flags=re.M)
    text = text.replace("emulator = false", "emulator = true")
    import pybullet_data  # the guide's stand-in arm, as step 1 copies it

    (tmp_path / "urdf").symlink_to(f"{pybullet_data.getDataPath()}/kuka_iiwa",
                                   target_is_directory=True)
    config = tmp_path / "first-trial.toml"
    config.write_text(text)
    done = run_malc("run", str(config), "--fast", "--no-status", "--trials", "1", "--json",
                    "--logs", str(tmp_path / "logs"), timeout=600)
    assert done.returncode == 0, done.stderr
    assert '"aborted":false' in done.stdout.replace(" ", "")
