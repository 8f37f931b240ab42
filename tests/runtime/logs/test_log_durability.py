"""A file malc puts in place survives a power cut the moment it is there: its data is on disk
before its name is (fsync of the file, then the link or rename), and its name is on disk before
anyone is told (fsync of the folder after it).

Checked on the system calls themselves, as the kernel saw them: the logger runs under
``strace`` (``-y`` names each descriptor's file), writer process included, and the order of
``fsync``, ``link``/``rename`` and ``unlink`` per process is read from its trace.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]

SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    sys.path.insert(0, {root!r})
    from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of
    from runtime.config import load_config
    from runtime.logs import RunLogger
    with RunLogger(Path({logs!r}), "run", load_config(), JOINTS) as logger:
        plan, desired = make_path(300)
        record = logger.begin_trial(0, plan, desired, {{}})
        fill_rows(record, 0, plan.ticks)
        logger.end_trial(record, summary_of(record, 0))
        print("ended", flush=True)
        assert logger.record_fault(1, "reset", "a fault after the trial") is None
    """
)

CALL = re.compile(r"^(\d+) +(\w+)\((.*)\) += (-?\d+)")


def traced(tmp_path: Path) -> tuple[Path, list[tuple[int, str, str]]]:
    """Run one logged trial under strace: the run folder and ``(pid, call, arguments)`` of every
    fsync, link, rename and unlink that succeeded, in the order each process made them."""
    if shutil.which("strace") is None:
        pytest.skip("no strace on this host")
    logs = tmp_path / "logs"
    out = tmp_path / "trace.txt"
    done = subprocess.run(
        ["strace", "-f", "-y", "-s", "4096", "-o", str(out), "-e",
         "trace=fsync,fdatasync,link,linkat,rename,renameat,renameat2,unlink,unlinkat",
         sys.executable, "-c", SCRIPT.format(root=str(ROOT), logs=str(logs))],
        capture_output=True, text=True, timeout=300)
    if "PTRACE" in done.stderr or "Operation not permitted" in done.stderr:
        pytest.skip(f"strace cannot trace here: {done.stderr.strip()[:200]}")
    assert done.returncode == 0 and "ended" in done.stdout, done.stderr
    calls = []
    pending: dict[int, tuple[str, str]] = {}
    for line in out.read_text().splitlines():
        # A call another thread interrupted is split in two lines: joined here.
        started = re.match(r"^(\d+) +(\w+)\((.*) <unfinished \.\.\.>$", line)
        if started:
            pending[int(started[1])] = (started[2], started[3])
            continue
        resumed = re.match(r"^(\d+) +<\.\.\. (\w+) resumed>(.*)\) += (-?\d+)", line)
        if resumed:
            name, args = pending.pop(int(resumed[1]))
            if int(resumed[4]) >= 0:
                calls.append((int(resumed[1]), name, args + resumed[3]))
            continue
        match = CALL.match(line)
        if match and int(match[4]) >= 0:
            calls.append((int(match[1]), match[2], match[3]))
    return logs / "run", calls


def position(calls: list[tuple[int, str, str]], pid: int, names: tuple[str, ...],
             *fragments: str, after: int = -1) -> int:
    """Index of process ``pid``'s first call named one of ``names``, after ``after``, whose
    arguments contain every fragment."""
    for i, (p, name, args) in enumerate(calls):
        if i > after and p == pid and name in names and all(f in args for f in fragments):
            return i
    raise AssertionError(f"no {names} with {fragments} after call {after}: {calls}")


LINKS = ("link", "linkat", "rename", "renameat", "renameat2")
FSYNC = ("fsync", "fdatasync")


def test_a_finished_trial_file_is_synced_before_its_name_and_its_folder_after(tmp_path):
    run_dir, calls = traced(tmp_path)
    part, final = run_dir / "trial-0000.mcap.part", run_dir / "trial-0000.mcap"
    assert final.is_file() and not part.exists()
    # The writer process links the finished .part to its name.
    i_link = next(i for i, (_, name, args) in enumerate(calls)
                  if name in LINKS and str(part) in args and str(final) in args)
    writer = calls[i_link][0]
    i_file = position(calls, writer, FSYNC, f"<{part}>")
    assert i_file < i_link, "the file's data must be on disk before its name"
    i_unlink = position(calls, writer, ("unlink", "unlinkat"), str(part), after=i_link)
    i_folder = position(calls, writer, FSYNC, f"<{run_dir}>", after=i_unlink)
    # ... and the folder synced before the writer answers (its next call is the next trial's).
    assert i_link < i_unlink < i_folder


def test_run_json_is_synced_before_it_replaces_the_old_one_and_its_folder_after(tmp_path):
    run_dir, calls = traced(tmp_path)
    run_json = run_dir / "run.json"
    # The last replacement: the fault recorded after the trial.
    i_rename = max(i for i, (_, name, args) in enumerate(calls)
                   if name in LINKS and f'"{run_json}"' in args)
    pid, _, args = calls[i_rename]
    temporary = re.search(r'"([^"]*\.run\.json\.[^"]*\.tmp)"', args)
    assert temporary, args
    i_file = max(i for i, (p, name, a) in enumerate(calls[:i_rename])
                 if p == pid and name in FSYNC and f"<{temporary[1]}>" in a)
    i_folder = position(calls, pid, FSYNC, f"<{run_dir}>", after=i_rename)
    assert i_file < i_rename < i_folder
    assert b"a fault after the trial" in run_json.read_bytes()
