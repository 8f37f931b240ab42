"""A run folder and its files are not trusted: planted links, a planted module, a second process,
hostile files. Each test runs the real ``malc`` and checks what it did and did not touch."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import orjson
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, DataEnd, Footer, Header, Metadata
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from runtime.logs import channels as ch
from runtime.logs.reader import MAX_TICKS, read_run, read_trial

MALC = Path(sys.executable).with_name("malc")  # the console script: sys.path[0] is not the cwd


def malc(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runtime", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A run folder with one finished trial (lockstep, sim)."""
    logs = tmp_path_factory.mktemp("logs")
    done = malc("run", "--fast", "--no-status", "--trials", "1", "--logs", str(logs))
    assert done.returncode == 0, done.stderr
    (run_dir,) = logs.iterdir()
    return run_dir


def copy_run(run_dir: Path, to: Path) -> Path:
    to.mkdir()
    for entry in run_dir.iterdir():
        (to / entry.name).write_bytes(entry.read_bytes())
    return to


# -- planted symlinks ---------------------------------------------------------------------------

def test_planted_symlinks_are_refused_and_never_written_through(finished_run, tmp_path):
    run_dir = copy_run(finished_run, tmp_path / "run")
    outside = tmp_path / "outside"
    outside.mkdir()
    victim = outside / "victim.txt"
    victim.write_text("keep me")
    # The names malc used to write (fixed temporaries) and the next trial's .part, dangling.
    (run_dir / "run.json.tmp").symlink_to(victim)
    (run_dir / "trial-0001.interrupted.mcap.tmp").symlink_to(victim)
    (run_dir / "trial-0001.mcap.part").symlink_to(outside / "created.mcap")
    result = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--trials", "1")
    assert result.returncode == 2, result.stderr
    assert "trial-0001.mcap.part: a symlink under a name malc writes" in result.stderr
    assert "Traceback" not in result.stderr
    assert victim.read_text() == "keep me" and not (outside / "created.mcap").exists()

    # Without the link under a trial's name the resume runs, and the other two stay untouched.
    (run_dir / "trial-0001.mcap.part").unlink()
    result = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--trials", "1")
    assert result.returncode == 0, result.stderr
    assert victim.read_text() == "keep me"
    trial_1 = run_dir / "trial-0001.mcap"
    assert trial_1.is_file() and not trial_1.is_symlink()
    assert (run_dir / "run.json.tmp").is_symlink()


def test_a_symlinked_run_json_is_not_read(finished_run, tmp_path):
    run_dir = copy_run(finished_run, tmp_path / "run")
    real = tmp_path / "elsewhere.json"
    (run_dir / "run.json").rename(real)
    (run_dir / "run.json").symlink_to(real)
    for args in (("replay", str(run_dir)), ("run", "--resume", str(run_dir), "--no-status")):
        result = malc(*args)
        assert result.returncode == 2 and "run.json: is a symlink" in result.stderr


# -- a module planted in the working directory --------------------------------------------------

def test_a_module_in_the_working_directory_never_runs(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    marker = tmp_path / "ran"
    for name in ("orjson", "mcap", "numpy", "zstandard"):
        (cwd / f"{name}.py").write_text(
            f"open({str(marker)!r}, 'a').write({name!r} + '\\n')\n"
            f"raise ImportError('planted {name}')\n"
        )
    logs = tmp_path / "logs"
    result = subprocess.run([str(MALC), "run", "--fast", "--no-status", "--trials", "1",
                             "--logs", str(logs)], capture_output=True, text=True, cwd=cwd,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert not marker.exists(), marker.read_text()
    (run_dir,) = logs.iterdir()
    assert (run_dir / "trial-0000.mcap").is_file()  # the writer process ran, with the real ones


# -- a second process on the same folder --------------------------------------------------------

def test_a_resume_of_a_live_run_is_refused_and_the_live_run_goes_on(tmp_path):
    logs = tmp_path / "logs"
    live = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", "--fast", "--no-status", "--forever", "--json",
         "--logs", str(logs)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not list(logs.glob("*/trial-0001.mcap")):
            assert time.monotonic() < deadline and live.poll() is None
            time.sleep(0.05)
        (run_dir,) = logs.iterdir()
        second = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--trials", "1")
        assert second.returncode == 2, second.stderr
        assert "in use by another malc process" in second.stderr
        assert live.poll() is None  # untouched: still learning
        before = len(list(run_dir.glob("trial-*.mcap")))
        deadline = time.monotonic() + 120  # the live run's next trial, however slow the host
        while len(list(run_dir.glob("trial-*.mcap"))) <= before:
            assert time.monotonic() < deadline and live.poll() is None, "the live run stalled"
            time.sleep(0.05)
        live.send_signal(signal.SIGTERM)
        stdout, stderr = live.communicate(timeout=60)
    finally:
        if live.poll() is None:
            live.kill()
            live.wait()
    assert live.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert orjson.loads(stdout.splitlines()[-1])["exit_code"] == 130
    run = read_run(run_dir)
    assert len(run.trials) >= before and not run.unreadable
    # And once the live run is gone, the resume is allowed.
    again = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--trials", "1")
    assert again.returncode == 0, again.stderr


# -- hostile files, read under a memory cap -----------------------------------------------------

CAP_BYTES = 1 << 30  # address space of the reading process


# Forks the capped ``malc replay`` from a small Python, not from pytest: Linux carries a process's
# peak RSS across exec, so a child forked from pytest (hundreds of MiB late in the suite) would
# report pytest's peak, not its own. Prints the child's exit code, peak RSS (KiB) and CPU seconds.
_CAPPED_LAUNCHER = """
import json, os, resource, subprocess, sys
cap = int(sys.argv[1])
def limit():
    if cap > 0:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
child = subprocess.Popen(sys.argv[2:], stdout=subprocess.DEVNULL, preexec_fn=limit)
_, status, usage = os.wait4(child.pid, 0)
print(json.dumps([os.waitstatus_to_exitcode(status), usage.ru_maxrss,
                  usage.ru_utime + usage.ru_stime]))
"""


def replay_capped(path: Path, cap: int = CAP_BYTES) -> tuple[int, str, float, float]:
    """``malc replay PATH`` under an address-space cap (default 1 GiB; 0: none): exit code,
    stderr, peak RSS (MiB) and CPU seconds of that process alone."""
    launched = subprocess.run(
        [sys.executable, "-I", "-c", _CAPPED_LAUNCHER, str(cap),
         sys.executable, "-m", "runtime", "replay", str(path)],
        capture_output=True, text=True, timeout=300,
    )
    assert launched.returncode == 0, launched.stderr
    code, maxrss_kib, cpu_s = orjson.loads(launched.stdout)
    return code, launched.stderr, maxrss_kib / 1024, cpu_s


def layout_metadata(ticks: int) -> Metadata:
    return Metadata(name=ch.METADATA_LAYOUT, metadata={
        "run_id": "bomb", "trial": "0", "plan_trial": "0", "ticks": str(ticks),
        "joint_names": '["shoulder","elbow"]', "malc_version": "0"})


def test_a_zstd_bomb_is_a_one_line_error_at_a_bounded_cost(tmp_path):
    # 1 GiB of zeros in one chunk: about 33 kB on disk.
    compressor = zstandard.ZstdCompressor(level=19)
    size = 1 << 30
    writer = compressor.compressobj(size=size)
    block = bytes(1 << 20)
    data = b"".join(writer.compress(block) for _ in range(size >> 20)) + writer.flush()
    assert len(data) < 100_000
    records = [Header(profile="", library="bomb"), layout_metadata(1001),
               Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0,
                     uncompressed_crc=0, uncompressed_size=size),
               DataEnd(data_section_crc=0),
               Footer(summary_start=0, summary_offset_start=0, summary_crc=0)]
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(MCAP0_MAGIC + builder.end() + MCAP0_MAGIC)
    # A chunk that claims little but holds the same gigabyte is read no further than its claim.
    records[2] = Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0,
                       uncompressed_crc=0, uncompressed_size=4096)
    for record in records:
        record.write(builder)
    liar = tmp_path / "liar.mcap"
    liar.write_bytes(MCAP0_MAGIC + builder.end() + MCAP0_MAGIC)
    for path, why in ((bomb, "over the 16777216 allowed"), (liar, "than its declared 4096")):
        code, stderr, rss_mib, cpu_s = replay_capped(path)
        assert code == 2, stderr
        assert len(stderr.strip().splitlines()) == 1 and why in stderr
        assert rss_mib < 300 and cpu_s < 20, (rss_mib, cpu_s)


def write_trial_file(path: Path, ticks: int, messages: int) -> None:
    """A trial file whose layout says ``ticks`` and which holds ``messages`` ticks of valid
    per-tick messages (more than ``ticks`` makes it a message bomb)."""
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="test")
        ids = {}
        for topic, schema in ch.SCHEMA_NAMES.items():
            sid = writer.register_schema(schema, ch.SCHEMA_ENCODING, ch.schema_text(schema))
            ids[topic] = writer.register_channel(topic, ch.MESSAGE_ENCODING, sid)
        writer.add_metadata(ch.METADATA_TRIAL, {})
        layout = layout_metadata(ticks)
        writer.add_metadata(layout.name, layout.metadata)
        two = [0.1, 0.2]
        for i in range(messages):
            t = 10**18 + i * 10**6
            sec, nsec = divmod(t, 10**9)
            payloads = {
                ch.JOINT_STATES: {"timestamp": {"sec": sec, "nsec": nsec},
                                  "name": ["shoulder", "elbow"], "position": two,
                                  "velocity": two, "effort": two},
                ch.COMMAND: {"tick": i, "time_ns": t, "t": i * 1e-3, "q_ref": two,
                             "qd_ref": two, "kp": two, "kd": two, "tau_ff": two},
                ch.DESIRED: {"tick": i, "time_ns": t, "t": i * 1e-3, "q": two, "qd": two,
                             "qdd": two},
                ch.TIMING: {"tick": i, "scheduled_ns": t, "actual_ns": t, "lateness_ns": 0,
                            "overrun": False},
            }
            for topic, payload in payloads.items():
                writer.add_message(ids[topic], t, orjson.dumps(payload), t, i)
        summary = {"run_id": "bomb", "arm": "arm1", "trial": 0, "law": "mac", "ticks": messages,
                   "max_error": [0.0, 0.0], "rms_error": [0.0, 0.0], "converged": False,
                   "aborted": False, "abort_reason": None, "overruns": 0, "lateness_p50_ns": 0,
                   "lateness_p99_ns": 0, "lateness_max_ns": 0, "missed_replies": 0}
        writer.add_message(ids[ch.TRIAL], t, orjson.dumps(summary), t, 0)
        writer.finish()


def test_a_message_bomb_is_a_one_line_error_at_a_bounded_cost(tmp_path):
    bomb = tmp_path / "bomb.mcap"
    write_trial_file(bomb, ticks=1001, messages=100_000)  # 100 times what the layout says
    code, stderr, rss_mib, cpu_s = replay_capped(bomb)
    assert code == 2, stderr
    assert "more /joint_states messages than the layout's 1001 ticks" in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert rss_mib < 300 and cpu_s < 20, (rss_mib, cpu_s)


def test_a_large_valid_trial_reads_in_memory_that_follows_its_record(tmp_path):
    big = tmp_path / "big.mcap"
    ticks = 100_000  # 400,000 valid messages
    write_trial_file(big, ticks=ticks, messages=ticks)
    assert big.stat().st_size > 5_000_000
    code, stderr, rss_mib, cpu_s = replay_capped(big)
    assert code == 0, stderr
    # The record is about 13 arrays of 100k x 2 doubles (20 MiB); the messages are not kept
    # (kept, they cost 1 GB for twice as many).
    assert rss_mib < 250, rss_mib
    assert np.isfinite(cpu_s)


# A layout that claims more than the file holds: without an address-space cap (under one, an
# allocation that fails is its own one-line error, which would hide one that succeeds), so the
# peak RSS shows what the claim cost.

@pytest.mark.parametrize(("ticks", "why"), [
    (MAX_TICKS + 1, f"beyond what malc writes ({MAX_TICKS} ticks"),
    (MAX_TICKS, f"holds 10 of the {MAX_TICKS} ticks its malc.layout metadata says"),
])
def test_a_huge_layout_is_a_one_line_error_in_bounded_memory(tmp_path, ticks, why):
    huge = tmp_path / "trial-0000.mcap"
    write_trial_file(huge, ticks=ticks, messages=10)
    code, stderr, rss_mib, cpu_s = replay_capped(huge, cap=0)
    assert code == 2, stderr
    assert len(stderr.strip().splitlines()) == 1 and why in stderr, stderr
    # Padding 12 million ticks of 2 joints to NaN would take 2 GiB.
    assert rss_mib < 300 and cpu_s < 20, (rss_mib, cpu_s)


def test_a_cut_trial_is_padded_to_its_layout_with_nothing_invented(tmp_path):
    part = tmp_path / "trial-0000.mcap.part"
    write_trial_file(part, ticks=100_000, messages=10)
    log = read_trial(part)
    assert log.record.plan.ticks == 100_000 and log.record.ticks_done == 10
    assert np.isnan(log.record.q[10:]).all() and np.isnan(log.record.plan.t[10:]).all()
    assert not log.record.actual_ns[10:].any() and not log.record.complete


# -- a trial file that is a symlink -------------------------------------------------------------

def test_a_symlinked_trial_file_is_refused_and_one_in_a_run_folder_is_named(finished_run,
                                                                            tmp_path):
    outside = tmp_path / "outside.mcap"
    outside.write_bytes((finished_run / "trial-0000.mcap").read_bytes())
    link = tmp_path / "trial-0000.mcap"
    link.symlink_to(outside)
    result = malc("replay", str(link))
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip() == (f"malc: error: {link}: is a symlink; malc does not follow "
                                     "links in a run folder")
    # In a run folder, the rest of the run replays and the link is named, not silently left out.
    run_dir = copy_run(finished_run, tmp_path / "run")
    (run_dir / "trial-0001.mcap").symlink_to(outside)
    result = malc("replay", str(run_dir))
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == ("malc: trial-0001.mcap: unreadable, left out "
                                     f"({run_dir / 'trial-0001.mcap'}: is a symlink; malc does "
                                     "not follow links in a run folder)")
    assert "1 trial(s)" in result.stdout
    run = read_run(run_dir)
    assert [t.trial for t in run.trials] == [0]
    assert [p.name for p, _ in run.unreadable] == ["trial-0001.mcap"]
