"""Numbers the documents state about what a command does are what the command does today.

Each claim is a document (or a command's help), a pattern whose group is the stated number, and
the run that measures it, deterministic (lockstep). A change to the learning law that changes a
count fails here, naming the text to update, rather than leaving it stale.
"""

from __future__ import annotations

import functools
import json
import re

import pytest

from tests.helpers.malc import ROOT, run_malc


@pytest.fixture(scope="module")
def lockstep_trials(tmp_path_factory):
    """Trials ``malc run CONFIG --fast`` plays until it converges (its last JSON line), run
    once per config."""
    logs = tmp_path_factory.mktemp("logs")

    @functools.cache
    def trials(config: str) -> int:
        done = run_malc("run", config, "--fast", "--no-status", "--json", "--logs", str(logs),
                        timeout=600)
        assert done.returncode == 0, done.stderr
        final = json.loads(done.stdout.splitlines()[-1])
        assert final["converged"], final
        return int(final["trials"])

    return trials


@functools.cache
def text_of(where: str) -> str:
    """A document's text, or ``malc <command> --help`` for ``help:<command>``."""
    if where.startswith("help:"):
        done = run_malc(where.removeprefix("help:"), "--help")
        assert done.returncode == 0, done.stderr
        return done.stdout
    return (ROOT / where).read_text(encoding="utf-8")


#: (where, pattern with the stated number as its group, the packaged config whose run counts)
CLAIMS = [
    ("help:run", r"malc run paper-example-2 --fast\s+the paper's own setting: (\d+) trials",
     "paper-example-2"),
]


@pytest.mark.parametrize(("where", "pattern", "config"), CLAIMS,
                         ids=[f"{w}:{c}" for w, _, c in CLAIMS])
def test_a_stated_trial_count_is_the_runs(lockstep_trials, where, pattern, config):
    found = re.findall(pattern, text_of(where))
    assert found, f"{where} no longer states it ({pattern!r}): update CLAIMS"
    measured = lockstep_trials(config)
    assert [int(n) for n in found] == [measured] * len(found), (
        f"{where} says {found} trials for {config}; malc run {config} --fast takes {measured}")


def test_the_run_help_names_every_packaged_arm():
    from runtime.config import packaged_configs

    helped = " ".join(text_of("help:run").split())
    for name in packaged_configs():
        if name != "paper-example-1":  # a linear plant, for malc check
            assert re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", helped), name
