"""Every command's exit code per failure class (runtime/DESIGN.md, Command line): 2 for bad input,
3 for a hardware or safety fault, 130 for a signal, each with one line on stderr and no
traceback. The class decides the code, not the command: a fault that leaves ``malc replay
--drive`` is a 3 as much as one in ``malc run``.

Signals are sent once the command shows it is under way (its first line of output), never
after a fixed sleep, so a loaded host changes nothing but how long a test waits.
"""

from __future__ import annotations

import queue
import signal
import socket
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tests.helpers.can_runs import can_config, malc_run
from tests.helpers.malc import run_malc


def one_line_error(result: subprocess.CompletedProcess, code: int) -> str:
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert "Traceback" not in result.stderr and lines, result.stderr
    assert lines[-1].startswith("malc: error: "), result.stderr
    return lines[-1]


# -- 2: bad input, every command -------------------------------------------------------------

@pytest.mark.parametrize(("args", "says"), [
    (["run", "{missing}", "--fast", "--no-status"], "{missing}: no such config file"),
    (["run", "{bad}", "--fast", "--no-status"], "loop.rate_hz"),
    (["paper", "--example", "2", "--figures", "{file}/figures"],
     "--figures: cannot create {file}/figures"),
    (["replay", "{missing}"], "no such file or run folder"),
    (["monitor", "--once", "--connect", "not-an-endpoint"], "--connect: 'not-an-endpoint'"),
    (["emulate", "{bad}"], "loop.rate_hz"),
    (["check", "{bad}"], "loop.rate_hz"),
    (["bench", "--soak", "--soak-case", "no-such-case"], "no-such-case"),
    (["config", "{bad}"], "loop.rate_hz"),
    (["dbc", "{bad}"], "loop.rate_hz"),
    (["foxglove-layout", "{missing}"], "{missing}: no such config file"),
])
def test_bad_input_is_one_line_and_exit_two_for_every_command(tmp_path, args, says):
    file = tmp_path / "a-file"
    file.write_text("not a folder\n")
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrate_hz = -1.0\n")
    names = {"missing": str(tmp_path / "missing.toml"), "file": str(file), "bad": str(bad)}
    result = run_malc(*[a.format(**names) for a in args], timeout=300)
    assert says.format(**names) in one_line_error(result, 2)


# -- 3: hardware and safety faults ------------------------------------------------------------

def test_a_motor_fault_in_a_run_is_exit_three(tmp_path):
    config = can_config(tmp_path, "[driver.mit_can.faults]\nerror_motor = 2\nerror_after = 200\n")
    code, lines, stderr = malc_run(tmp_path, str(config), "--trials", "1")
    assert code == 3, stderr
    assert lines[-1]["exit_code"] == 3 and "motor 2" in lines[-1]["reason"], lines[-1]
    assert "Traceback" not in stderr


def without_feedforward_at(src: Path, dst: Path, tick: int) -> None:
    """Copy a trial file with one tick's feedforward made non-finite (JSON null)."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = list(reader.iter_metadata())
        messages = list(reader.iter_messages(log_time_order=False))
    with open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start()
        schemas = {s.id: writer.register_schema(s.name, s.encoding, s.data)
                   for s in summary.schemas.values()}
        channels = {c.id: writer.register_channel(c.topic, c.message_encoding,
                                                  schemas[c.schema_id])
                    for c in summary.channels.values()}
        for m in metadata:
            writer.add_metadata(m.name, m.metadata)
        for _, channel, message in messages:
            data = message.data
            if channel.topic == "/malc/command":
                body = orjson.loads(data)
                if body["tick"] == tick:
                    body["tau_ff"] = [None] * len(body["tau_ff"])
                    data = orjson.dumps(body)
            writer.add_message(channels[channel.id], message.log_time, data,
                               message.publish_time, message.sequence)
        writer.finish()


def test_a_hardware_fault_while_replay_drives_is_exit_three_not_two(tmp_path):
    logs = tmp_path / "logs"
    done = run_malc("run", "--fast", "--no-status", "--trials", "1", "--logs", str(logs))
    assert done.returncode == 0, done.stderr
    (run_dir,) = logs.iterdir()
    trial = run_dir / "trial-0000.mcap"
    without_feedforward_at(trial, tmp_path / "trial.mcap", tick=300)
    trial.write_bytes((tmp_path / "trial.mcap").read_bytes())
    result = run_malc("replay", str(run_dir), "--drive", "sim")
    line = one_line_error(result, 3)
    # The simulated motors refuse a non-finite torque as real ones refuse a corrupt frame.
    assert line.startswith("malc: error: replay --drive: trial 0: ")
    assert "non-finite torque command" in line


# -- 130: a signal, every command that runs until told ------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Started:
    """A ``malc`` command in the background, its output read as it comes."""

    def __init__(self, *args: str) -> None:
        self.process = subprocess.Popen([sys.executable, "-m", "runtime", *args],
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[tuple[str, str]] = queue.Queue()
        self.out: dict[str, list[str]] = {"stdout": [], "stderr": []}
        for name in ("stdout", "stderr"):
            threading.Thread(target=self._read, args=(name,), daemon=True).start()

    def _read(self, name: str) -> None:
        for line in getattr(self.process, name):
            self.out[name].append(line)
            self.lines.put((name, line))

    def wait_for(self, stream: str, text: str, timeout: float = 240.0) -> None:
        """Until ``text`` appears in a line on ``stream`` (the command is under way)."""
        while True:
            try:
                name, line = self.lines.get(timeout=timeout)
            except queue.Empty:
                raise AssertionError(f"no {text!r} on {stream} in {timeout} s: {self.out}") \
                    from None
            if name == stream and text in line:
                return

    def stop(self, signum: int) -> tuple[int, str]:
        self.process.send_signal(signum)
        try:
            code = self.process.wait(timeout=120)
        finally:
            if self.process.poll() is None:
                self.process.kill()
                self.process.wait()
        self.process.stdout.close()
        return code, "".join(self.out["stderr"])


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    logs = tmp_path_factory.mktemp("logs")
    done = run_malc("run", "--fast", "--no-status", "--trials", "1", "--logs", str(logs))
    assert done.returncode == 0, done.stderr
    (run_dir,) = logs.iterdir()
    return run_dir


def commands(finished_run: Path) -> dict[str, tuple[list[str], str, str]]:
    """Per command: its arguments, and the stream and text showing it is under way."""
    port = free_port()
    channel = f"malc-exit-{uuid.uuid4().hex[:8]}"
    return {
        "run": (["run", "--no-status", "--forever", "--json", "--logs",
                 str(finished_run.parent / "more")], "stdout", '"trial":0'),
        "paper": (["paper", "--example", "2"], "stdout", "iteration"),
        "replay": (["replay", str(finished_run), "--foxglove", f"127.0.0.1:{port}"], "stderr",
                   "replay: serving run"),
        "monitor": (["monitor", "--connect", f"tcp/127.0.0.1:{port}"], "stdout", "ARM"),
        "emulate": (["emulate", "can-emulated", "--interface", "virtual", "--channel", channel],
                    "stderr", "Ctrl-C to stop"),
        "bench": (["bench", "--quick"], "stderr", "malc bench: "),
    }


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("command", ["run", "paper", "replay", "monitor", "emulate", "bench"])
def test_a_signal_is_exit_130_for_every_command_that_runs_until_told(finished_run, command,
                                                                      signum):
    args, stream, text = commands(finished_run)[command]
    started = Started(*args)
    started.wait_for(stream, text)
    code, stderr = started.stop(signum)
    assert code == 130, (code, stderr)
    assert "Traceback" not in stderr, stderr
