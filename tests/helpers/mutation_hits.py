"""mutmut's record of which test reaches which function, extended to the processes tests start.

mutmut (3.10) runs each mutant against the tests that reached the mutated function in its stats
run, and it learns that from the trampolines of the mutated code, in the test process only. Most
of malc's command-line, log-writer and replay code runs in processes a test starts (``python -m
runtime``, the log writer process): its mutants would be "reached by no test" and never run.

Two halves, both only active in mutmut's stats run:

- as a pytest plugin (``pytest_add_cli_args_stats_run = ["-p", "tests.helpers.mutation_hits"]``
  in ``[tool.mutmut]``), it points every process the tests start at a folder for their hits
  (``MALC_MUTMUT_HITS``) and at this file (``MALC_MUTMUT_HOOK``), and before mutmut credits a
  test with the functions it reached, adds the hits of the processes started during that test;
- in those processes, run by the ``malc-mutmut-hits.pth`` line that ``.ci/mutation`` puts in the
  virtual environment (so that it runs in an isolated ``python -I`` too, as the log writer is),
  it writes the process's own hits at exit, under the test that was running
  (``PYTEST_CURRENT_TEST``, which pytest sets and every child inherits).

Without ``MALC_MUTMUT_HOOK`` in the environment the ``.pth`` line does nothing; without mutmut's
stats run the plugin is not loaded.
"""

from __future__ import annotations

import json
import os
import tempfile
import uuid
from pathlib import Path

PTH_LINE = (
    'import os; _hook = os.environ.get("MALC_MUTMUT_HOOK"); '
    '_hook and exec(compile(open(_hook).read(), _hook, "exec"), {"__name__": "malc_mutmut_hook"})'
    "\n"
)
"""The ``.pth`` line (``site`` runs a ``.pth`` line that starts with ``import``)."""


def _test_of(current: str) -> str:
    """``tests/x.py::test_y[1] (call)`` -> ``tests/x.py::test_y[1]``."""
    return current.rsplit(" (", 1)[0]


def _write_hits_at_exit() -> None:
    """In a process a test started: its hits, at exit, to ``MALC_MUTMUT_HITS``."""
    import atexit

    def write() -> None:
        try:
            from mutmut.state import state
        except ImportError:
            return
        hits = sorted(state()._stats)
        test = os.environ.get("PYTEST_CURRENT_TEST")
        if not hits or not test:
            return
        folder = Path(os.environ["MALC_MUTMUT_HITS"])
        path = folder / f"{os.getpid()}-{uuid.uuid4().hex}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"test": _test_of(test), "hits": hits}))
        tmp.rename(path)

    atexit.register(write)


if __name__ == "malc_mutmut_hook":
    _write_hits_at_exit()


# -- the pytest plugin (mutmut's stats run) ------------------------------------------------------

_folder: Path | None = None


def pytest_configure(config: object) -> None:
    global _folder
    _folder = Path(tempfile.mkdtemp(prefix="malc-mutmut-hits-"))
    os.environ["MALC_MUTMUT_HITS"] = str(_folder)
    os.environ["MALC_MUTMUT_HOOK"] = str(Path(__file__).resolve())


def _take(nodeid: str) -> set[str]:
    """The hits of processes that ran under test ``nodeid``, their files removed."""
    found: set[str] = set()
    if _folder is None:
        return found
    for path in _folder.glob("*.json"):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if data["test"] == nodeid:
            found.update(data["hits"])
            path.unlink()
    return found


def pytest_runtest_teardown(item: object, nextitem: object) -> None:
    # mutmut's own teardown hook credits the test with what is in its hit set; this one runs
    # first (plugins registered later run first) and adds what the test's processes reached.
    from mutmut.state import state

    state()._stats.update(_take(item.nodeid))  # type: ignore[attr-defined]
