"""Numbers the documents state about what a command does are what the command does today.

Each claim is a document (or a command's help), a pattern whose groups are the stated numbers,
and the lockstep run that measures them (deterministic, and what a real-time run gives too: the
simulation advances one period per tick either way). A change to the learning law that changes
a count or an error fails here, naming the text to update, rather than leaving it stale.
"""

from __future__ import annotations

import functools
import json
import math
import re

import pytest

from tests.helpers.malc import ROOT, run_malc


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """``malc run CONFIG --fast --json``, once per config: its trials' summaries (the last one
    the run's line)."""
    logs = tmp_path_factory.mktemp("logs")

    @functools.cache
    def run(config: str) -> tuple[dict, ...]:
        done = run_malc("run", config, "--fast", "--no-status", "--json", "--logs", str(logs),
                        timeout=600)
        assert done.returncode == 0, done.stderr
        lines = tuple(json.loads(line) for line in done.stdout.splitlines())
        assert lines[-1]["converged"], lines[-1]
        return lines

    return run


@functools.cache
def text_of(where: str) -> str:
    """A document's text, or ``malc <command> --help`` for ``help:<command>``."""
    if where.startswith("help:"):
        done = run_malc(where.removeprefix("help:"), "--help")
        assert done.returncode == 0, done.stderr
        return done.stdout
    return " ".join((ROOT / where).read_text(encoding="utf-8").split())


#: (where, pattern with the stated trial count as its group, the packaged config whose run counts)
TRIAL_COUNTS = [
    ("help:run", r"malc run paper-example-2 --fast\s+the paper's own setting: (\d+) trials",
     "paper-example-2"),
    ("runtime/learning/LEARNING.md", r"is below 1 degree after \*\*(\d+)\*\* trials \(`malc run "
     r"paper-example-2 --fast`", "paper-example-2"),
    ("README.md", r"malc: converged after (\d+) trials; logs in", "default"),
]


@pytest.mark.parametrize(("where", "pattern", "config"), TRIAL_COUNTS,
                         ids=[f"{w}:{c}" for w, _, c in TRIAL_COUNTS])
def test_a_stated_trial_count_is_the_runs(lockstep_run, where, pattern, config):
    found = re.findall(pattern, text_of(where))
    assert found, f"{where} no longer states it ({pattern!r}): update TRIAL_COUNTS"
    measured = lockstep_run(config)[-1]["trials"]
    assert [int(n) for n in found] == [measured] * len(found), (
        f"{where} says {found} trials for {config}; malc run {config} --fast takes {measured}")


def test_the_readmes_example_trial_lines_are_the_default_runs(lockstep_run):
    """README's "What malc prints": each trial line's errors, as a run prints them (deg, to
    three decimals)."""
    stated = re.findall(r"trial +(\d+) +max \|e\| deg: shoulder ([\d.]+) +elbow ([\d.]+)",
                        text_of("README.md"))
    assert stated, "README.md has no example trial line"
    trials = lockstep_run("default")[:-1]
    for index, shoulder, elbow in stated:
        summary = trials[int(index)]
        assert [f"{math.degrees(e):.3f}" for e in summary["max_error"]] == [shoulder, elbow]
    assert len(stated) == len(trials), "the example shows the whole run"


def test_the_run_help_names_every_packaged_arm():
    from runtime.config import packaged_configs

    helped = text_of("help:run")
    for name in packaged_configs():
        if name != "paper-example-1":  # a linear plant, for malc check
            assert re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", helped), name
