"""Running a document's commands as printed: its indented code blocks, one command per line (a
heredoc with its body and terminator is one command), in one bash shell in an empty folder, in a
network namespace of its own where the system allows one (the commands listen on malc's fixed
ports, 7447 and 8765).

The README's tour (``tests/cli/test_tour.py``) and the bring-up guide
(``tests/cli/test_bringup.py``) are run this way.
"""

from __future__ import annotations

import re
import shlex
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

VENV = Path(sys.executable).parent.parent
"""The installed environment the tests run from (the set-up's ``.venv``)."""


def code_blocks(text: str) -> list[list[str]]:
    """Every indented code block of a markdown text, its lines without the indentation."""
    blocks: list[list[str]] = []
    current: list[str] = []
    for line in text.splitlines():
        if line.startswith("    ") or (current and not line.strip()):
            current.append(line[4:])
        else:
            if current:
                blocks.append(current)
            current = []
    if current:
        blocks.append(current)
    return [block for block in blocks if any(x.strip() for x in block)]


_HEREDOC = re.compile(r"<<-?\s*'?\"?(\w+)'?\"?")


def commands(block: list[str]) -> list[str]:
    """The block's commands: each non-blank line, a heredoc up to its terminator as one."""
    found: list[str] = []
    lines = iter(block)
    for line in lines:
        if not line.strip() or line.startswith("#"):
            continue
        command = [line]
        heredoc = _HEREDOC.search(line)
        if heredoc:
            for body in lines:
                command.append(body)
                if body == heredoc.group(1):
                    break
        found.append("\n".join(command))
    return found


@dataclass
class Step:
    """One command of a document: its text, the exit code its comment promises (``(exit N)``),
    and the block's first comment line (``# needs the bus``), if any."""

    command: str
    expected: int
    flag: str


def steps(text: str) -> list[Step]:
    found = []
    for block in code_blocks(text):
        flag = block[0].lstrip("# ").strip() if block[0].startswith("#") else ""
        for command in commands(block):
            first = command.splitlines()[0]
            code = re.search(r"#.*\(exit (\d+)\)", first)
            found.append(Step(command, int(code.group(1)) if code else 0, flag))
    return found


def private_network() -> list[str] | None:
    """A command prefix that runs in a network namespace with its own loopback, or None.

    ``unshare -n`` where the user may (root keeps its right to ask for SCHED_FIFO there), else
    ``unshare -rn``, a user namespace too (the real-time loop then runs with normal scheduling).
    """
    if not (shutil.which("unshare") and shutil.which("ip")):
        return None
    for prefix in (["unshare", "-n"], ["unshare", "-rn"]):
        probe = subprocess.run([*prefix, "ip", "link", "set", "lo", "up"], capture_output=True,
                               timeout=30)
        if probe.returncode == 0:
            return prefix
    return None


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def marked_script(commands: list[str], prelude: list[str] = (), coda: list[str] = ()) -> str:
    """A bash script running ``commands`` in order, each between ``@@@ i command`` and
    ``@@@ i = exit code`` lines, stderr into stdout."""
    script = ["exec 2>&1", *prelude]
    for i, command in enumerate(commands):
        script += [f"echo {shlex.quote(f'@@@ {i} {command}')}", command,
                   f"echo \"@@@ {i} = $?\""]
    return "\n".join([*script, *coda])


def outputs(output: str, commands: list[str]) -> list[tuple[int | None, str]]:
    """Each command's exit code (None if it never ended) and what it printed."""
    codes = {int(i): int(code) for i, code in re.findall(r"^@@@ (\d+) = (\d+)$", output, re.M)}
    found = []
    for i, command in enumerate(commands):
        shown = output.split(f"@@@ {i} {command}\n", 1)[-1].split(f"@@@ {i} = ", 1)[0]
        found.append((codes.get(i), shown))
    return found


def run_in_shell(script: str, cwd: Path, *, ports: tuple[int, ...], timeout: float) -> str:
    """Run ``script`` in bash in ``cwd``, in a private network namespace where the system allows
    one (else it needs ``ports`` free, and raises ``PortsTaken``); its output."""
    prefix = private_network()
    if prefix is None:
        if not all(port_free(p) for p in ports):
            raise PortsTaken(f"ports {ports} taken and no private network namespace is available")
        shell = ["bash", "-c", script]
    else:
        shell = [*prefix, "bash", "-c", "ip link set lo up\n" + script]
    done = subprocess.run(shell, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(cwd), "LANG": "C.UTF-8"})
    return done.stdout


class PortsTaken(RuntimeError):
    """The fixed ports a document's commands use are taken, and no namespace isolates them."""


def slow_venv(folder: Path, delay_s: float) -> Path:
    """A ``.venv`` in ``folder`` that is the installed environment, except that its ``malc``
    takes ``delay_s`` longer to start a daemon (``malc run ... --forever``): a loaded host."""
    venv = folder / ".venv"
    (venv / "bin").mkdir(parents=True)
    shutil.copy(VENV / "pyvenv.cfg", venv / "pyvenv.cfg")
    (venv / "lib").symlink_to(VENV / "lib")
    (venv / "bin" / "python").symlink_to(VENV / "bin" / "python")
    activate = (VENV / "bin" / "activate").read_text().replace(str(VENV), str(venv))
    (venv / "bin" / "activate").write_text(activate)
    malc = venv / "bin" / "malc"
    malc.write_text(f'#!/bin/sh\ncase " $* " in *" run "*" --forever "*) sleep {delay_s:g};; '
                    f'esac\nexec {VENV / "bin" / "malc"} "$@"\n')
    malc.chmod(0o755)
    return venv
