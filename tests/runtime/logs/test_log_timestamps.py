"""The time stamps of every channel of a trial file are the tick's actual time, not its schedule.

A trial is played through the real loop and the sim driver into a real ``RunLogger``, on a clock
that wakes a different, known number of nanoseconds late on every tick (within the period, so
the deadline grid stays fixed), and the file is read back with the mcap library's own reader.
With a clock that is never late the scheduled and actual times coincide and a channel stamped
with the wrong one would pass, so the lateness here is never zero after tick 0.
"""

from __future__ import annotations

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from runtime.bench.suite import bench_config, hold_trial
from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop
from runtime.logs import RunLogger
from runtime.logs import channels as ch
from runtime.trial import TrialSummary

PERIOD_NS = 1_000_000


class JitteryClock(LockstepClock):
    """Simulated time that wakes ``(7919 i) mod 400 us`` late at tick ``i`` (never twice alike)."""

    def __init__(self) -> None:
        super().__init__()  # starts at the wall clock's now, as a real run's times do
        self.ticks = 0

    def wait_until(self, deadline_ns: int) -> int:
        late = (7919 * self.ticks) % 400_000
        self.ticks += 1
        return super().wait_until(deadline_ns) + late


@pytest.fixture(scope="module")
def trial_file(tmp_path_factory):
    """A played trial's record and its file's messages by topic: (log, publish, seq, payload)."""
    config = bench_config()
    plan, desired = hold_trial(config, 0.3)
    root = tmp_path_factory.mktemp("logs")
    with RunLogger(root, "run", load_config(), list(config.arm.joints)) as logger:
        record = logger.begin_trial(0, plan, desired, {"law": "mac"})
        with build_driver(config) as driver:
            driver.enable()
            Loop(driver, JitteryClock(), PERIOD_NS).play(record)
        summary = TrialSummary.of(record, run_id="run", arm="arm1", trial=0, law="mac",
                                  tolerance=0.01)
        path = logger.end_trial(record, summary)
        actual, scheduled = record.actual_ns.copy(), record.scheduled_ns.copy()
        ticks = record.ticks_done
    messages: dict[str, list[tuple[int, int, int, dict]]] = {}
    with open(path, "rb") as f:
        for _, channel, m in make_reader(f).iter_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append(
                (m.log_time, m.publish_time, m.sequence, orjson.loads(m.data))
            )
    return actual, scheduled, ticks, messages


def test_the_trial_was_played_late_on_every_tick_but_the_first(trial_file):
    actual, scheduled, ticks, _ = trial_file
    assert ticks == actual.size == 300
    late = actual - scheduled
    assert np.all(late[1:] > 0) and len(set(late.tolist())) == ticks
    assert np.all(np.diff(scheduled) == PERIOD_NS)  # no overrun: the grid stayed put


@pytest.mark.parametrize("topic", sorted(ch.PER_TICK))
def test_every_per_tick_message_is_logged_and_published_at_its_ticks_actual_time(
    trial_file, topic
):
    actual, _, ticks, messages = trial_file
    rows = messages[topic]
    assert [seq for _, _, seq, _ in rows] == list(range(ticks))  # one per tick, in order
    log = np.array([t for t, _, _, _ in rows])
    publish = np.array([t for _, t, _, _ in rows])
    assert np.array_equal(log, actual), f"{topic}: log time is not the tick's actual time"
    assert np.array_equal(publish, actual), f"{topic}: publish time is not the actual time"


def test_the_time_inside_every_message_is_the_ticks_actual_time(trial_file):
    actual, scheduled, _, messages = trial_file
    stamps = {
        ch.JOINT_STATES: [
            m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"]
            for *_, m in messages[ch.JOINT_STATES]
        ],
        ch.COMMAND: [m["time_ns"] for *_, m in messages[ch.COMMAND]],
        ch.DESIRED: [m["time_ns"] for *_, m in messages[ch.DESIRED]],
        ch.TIMING: [m["actual_ns"] for *_, m in messages[ch.TIMING]],
    }
    assert set(stamps) == set(ch.PER_TICK), "a per-tick channel this test does not know"
    for topic, times in stamps.items():
        assert np.array_equal(np.array(times), actual), f"{topic} is not stamped with actual_ns"
    timing = [m for *_, m in messages[ch.TIMING]]
    assert np.array_equal([m["scheduled_ns"] for m in timing], scheduled)
    assert np.array_equal([m["lateness_ns"] for m in timing], actual - scheduled)
    for m in messages[ch.JOINT_STATES][:3]:
        assert 0 <= m[3]["timestamp"]["nsec"] < 1_000_000_000


def test_the_trial_summary_is_stamped_with_the_last_ticks_actual_time(trial_file):
    actual, _, _, messages = trial_file
    ((log, publish, _, summary),) = messages[ch.TRIAL]
    assert log == publish == actual[-1]
    assert summary["trial"] == 0 and summary["ticks"] == actual.size
