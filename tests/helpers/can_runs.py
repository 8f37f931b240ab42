"""Running malc over the emulated CAN motors: a config beside the packaged can-emulated one,
and `malc run` on it with its JSON lines."""

from __future__ import annotations

import subprocess
import sys
import uuid
from importlib import resources
from pathlib import Path

import orjson

PACKAGED = resources.files("runtime.config") / "packaged" / "can-emulated.toml"


def can_config(tmp_path: Path, extra: str = "") -> Path:
    """The packaged can-emulated config with ``extra`` TOML appended."""
    path = tmp_path / f"can-{uuid.uuid4().hex[:8]}.toml"
    path.write_text(PACKAGED.read_text(encoding="utf-8") + "\n" + extra, encoding="utf-8")
    return path


def malc_run(tmp_path: Path, *args: str, json: bool = True) -> tuple[int, list[dict], str]:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime",
            "run",
            *args,
            "--no-status",
            *(["--json"] if json else []),
            "--logs",
            str(tmp_path / "logs"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    lines = [orjson.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return done.returncode, lines, done.stderr
