"""The README's set-up and tour, run exactly as the README prints them.

The set-up's install is what ``.ci/run`` does on a fresh machine (checked below against the
README's text); this test runs the set-up's first run and then every tour command verbatim, in
one shell and in order, in an empty folder that holds only ``.venv`` (a link to the installed
environment), as a fresh clone's root would after the set-up. A command's expected exit code is
0 unless its README comment says ``(exit N)``.

The tour's runs publish status on malc's default port, 127.0.0.1:7447, and serve Foxglove's on
8765. So that it cannot collide with another malc on a shared machine, the shell runs in a
network namespace of its own (a private loopback) where the system allows one; otherwise it needs
those ports free and is skipped with the reason when they are not. Beside the tour's commands, a
Foxglove client plays the person with the Foxglove app open (``tests/helpers/foxglove_watcher.py``:
it connects to ws://127.0.0.1:8765 whenever a live view is there), as the tour's live lines ask.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

from runtime.errors import EXIT_SAFETY
from tests.helpers.guides import port_free, private_network
from tests.helpers.malc import ROOT

README = (ROOT / "README.md").read_text()


def section(title: str) -> str:
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", README, re.M | re.S)
    assert match, f"README has no section {title!r}"
    return match.group(1)


def code_lines(text: str) -> list[str]:
    """The lines of a section's indented code blocks, indentation removed."""
    return [line[4:] for line in text.splitlines() if line.startswith("    ") and line.strip()]


def setup_commands() -> list[str]:
    return code_lines(section("Set-up"))


def tour_commands() -> list[tuple[str, int]]:
    """Each tour line without its comment, and the exit code its comment promises."""
    commands = []
    for line in code_lines(section("A short tour")):
        command, _, comment = line.partition("  #")
        expected = re.search(r"\(exit (\d+)\)", comment)
        commands.append((command.strip(), int(expected.group(1)) if expected else 0))
    return commands


HOST_STALLS = "overrun budget exceeded"
INSTALL = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]'"


def test_the_set_up_is_two_commands_and_ci_does_them():
    install_and_run, tests = setup_commands()
    assert install_and_run.startswith(INSTALL + " && ")
    assert tests == ".venv/bin/python -m pytest -q -n auto --dist loadfile"  # a worker per CPU
    ci = (ROOT / ".ci" / "run").read_text()
    assert "python3 -m venv .venv" in ci and ".venv/bin/pip install -q -e '.[test]'" in ci
    assert ci.rstrip().endswith(tests)  # the README's test command, which includes this test


def test_the_tour_uses_the_template_and_a_venv_it_activates():
    commands = [c for c, _ in tour_commands()]
    assert commands[0] == ". .venv/bin/activate"
    assert "malc config > my-arm.toml" in commands
    assert any(c.startswith("malc monitor --once") for c in commands)
    # Nothing in the tour needs hardware, vcan or a value the reader must fill in.
    assert not any("<" in c or "vcan" in c or "socketcan" in c for c in commands)


def test_the_tour_runs_as_printed(tmp_path):
    venv = Path(sys.executable).parent.parent
    assert (venv / "bin" / "activate").is_file(), "the tests run from the set-up's .venv"
    (tmp_path / ".venv").symlink_to(venv)
    run_part = setup_commands()[0].removeprefix(INSTALL + " && ")
    steps = [(run_part, 0), *tour_commands()]
    watcher = ROOT / "tests" / "helpers" / "foxglove_watcher.py"
    # Not a job of the tour's shell (a subshell starts it), so the tour's %1 stays its own.
    script = ["exec 2>&1", f"(exec .venv/bin/python {watcher} ws://127.0.0.1:8765 watcher.log "
                           f"> watcher.out 2>&1 &)"]
    for i, (command, _) in enumerate(steps):
        script += [f"echo {shlex.quote(f'@@@ {i} {command}')}", command, f"echo \"@@@ {i} = $?\""]
    script.append("kill $(sed -n 's/^pid //p' watcher.log)")
    prefix = private_network()
    if prefix is None:
        if not (port_free(7447) and port_free(8765)):
            pytest.skip("port 7447 or 8765 is taken and no private network namespace is "
                        "available")
        shell = ["bash", "-c", "\n".join(script)]
    else:
        shell = [*prefix, "bash", "-c", "ip link set lo up\n" + "\n".join(script)]
    done = subprocess.run(shell, cwd=tmp_path, capture_output=True, text=True, timeout=900,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "LANG": "C.UTF-8"})
    output = done.stdout
    (tmp_path / "tour.log").write_text(output)
    codes = {int(i): int(code) for i, code in re.findall(r"^@@@ (\d+) = (\d+)$", output, re.M)}
    failures = []
    for i, (command, expected) in enumerate(steps):
        if i not in codes:
            failures.append(f"the tour stopped before {command!r}:\n{output[-3000:]}")
            break
        shown = output.split(f"@@@ {i} {command}\n", 1)[-1].split(f"@@@ {i} = ", 1)[0]
        if "Traceback" in shown:
            failures.append(f"{command!r} printed a traceback:\n{shown}")
        elif codes[i] == EXIT_SAFETY and expected == 0 and HOST_STALLS in shown:
            # A real-time run on a host that takes the CPU away for tens of ms at a time aborts
            # safely on its overrun budget, as the README says such a machine makes it do.
            warnings.warn(f"{command!r}: the host's stalls aborted the real-time run", stacklevel=1)
        elif codes[i] != expected:
            failures.append(f"{command!r} exited {codes[i]}, not {expected}:\n{shown}")
    assert not failures, "\n\n".join(failures)
    # What the tour made is what it says it made.
    config = tomllib.loads((tmp_path / "my-arm.toml").read_text())
    assert config["arm"]["name"] == "arm1" and "driver" in config
    figures = {p.name for p in (tmp_path / "fig").iterdir()}
    assert {"fig1_example1_mac.png", "error_per_iteration.png", "tracking_error.png",
            "torque.png"} <= figures
    runs = [p for p in (tmp_path / "logs").iterdir() if (p / "run.json").is_file()]
    assert len(runs) == sum(1 for c, _ in steps if c.startswith(("malc run", ".venv/bin/malc run")))
    assert "verify: ok" in output and "converged" in output
    assert sorted(p.name for p in (tmp_path / "bag").iterdir()) == ["bag.mcap", "metadata.yaml"]
    # The live lines were watched: the run and the replay each say so.
    assert re.search(r"^malc: foxglove: watched by \d+ clients? \(client", output, re.M), output
    assert re.search(r"^replay: Foxglove client \d+ connected$", output, re.M), output
    assert (tmp_path / "watcher.log").read_text().count("connected") >= 2
