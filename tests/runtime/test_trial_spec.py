"""``runtime.trial``: the arrays one trial is made of and the figures a trial is judged by.

The desired path's and plan's shapes, the feedforward clamp (the command as sent), the bit-for-
bit comparison ``malc replay --verify`` rests on, the record's measures over the ticks it
played, and the summary: what is converged, what is left out, what a message must carry.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from runtime.trial import ABSENT, DesiredPath, Plan, Record, TrialSummary


def path(ticks: int = 5, joints: int = 2, period: float = 0.002) -> DesiredPath:
    t = np.arange(ticks) * period
    q = np.column_stack([np.linspace(0.1, 0.5, ticks) * (j + 1) for j in range(joints)])
    return DesiredPath(t=t, q=q, qd=np.ones((ticks, joints)), qdd=np.zeros((ticks, joints)))


def plan(ticks: int = 5, joints: int = 2, trial: int = 0) -> Plan:
    rng = np.random.default_rng(ticks * 10 + joints)
    return Plan(trial=trial, t=np.arange(ticks) * 0.002, q_ref=rng.normal(size=(ticks, joints)),
                qd_ref=rng.normal(size=(ticks, joints)), tau_ff=rng.normal(size=(ticks, joints)),
                kp=np.array([100.0, 50.0][:joints]), kd=np.array([10.0, 5.0][:joints]))


def played(ticks_done: int, error: float = 0.01, ticks: int = 5) -> Record:
    p, d = plan(ticks), path(ticks)
    record = Record.allocate(p, d)
    record.q[:ticks_done] = d.q[:ticks_done] - error
    record.progress[0] = ticks_done
    return record


def test_a_desired_path_knows_its_ticks_joints_period_and_start():
    d = path(ticks=7, joints=3, period=0.004)
    assert d.ticks == 7 and d.joints == 3
    assert d.period == pytest.approx(0.004, rel=1e-12)
    assert np.array_equal(d.start, d.q[0])


def test_a_plan_knows_its_ticks_and_joints():
    p = plan(ticks=6, joints=1)
    assert p.ticks == 6 and p.joints == 1


def test_the_feedforward_is_clamped_per_joint_in_place_or_in_a_copy():
    p = plan()
    p.tau_ff[:] = [[3.0, -3.0], [0.5, -0.2], [-4.0, 2.5], [1.0, 1.0], [0.0, 0.0]]
    same = p.tau_ff
    assert p.clamp_feedforward(np.array([2.0, 1.0])) is p
    assert p.tau_ff is same  # in place
    assert p.tau_ff.tolist() == [[2.0, -1.0], [0.5, -0.2], [-2.0, 1.0], [1.0, 1.0], [0.0, 0.0]]
    frozen = plan()
    frozen.tau_ff[:] = 3.0
    frozen.tau_ff.flags.writeable = False
    kept = frozen.tau_ff
    frozen.clamp_feedforward([2.0, 4.0])
    assert frozen.tau_ff is not kept and kept.tolist()[0] == [3.0, 3.0]  # a copy: not written
    assert frozen.tau_ff[:, 0].tolist() == [2.0] * 5 and frozen.tau_ff[:, 1].tolist() == [3.0] * 5


def test_a_plan_within_its_limit_is_left_as_it_is():
    p = plan()
    p.tau_ff[:] = 1.0
    p.tau_ff[2, 1] = 2.0  # exactly at the limit: within it
    p.tau_ff.flags.writeable = False
    before = p.tau_ff
    p.clamp_feedforward([2.0, 2.0])
    assert p.tau_ff is before


@pytest.mark.parametrize("name", ["q_ref", "qd_ref", "tau_ff"])
def test_the_first_difference_is_found_bit_for_bit_at_its_tick(name):
    a, b = plan(), plan()
    assert a.equals(b) and a.first_difference(b) is None
    getattr(b, name)[3, 1] = np.nextafter(getattr(b, name)[3, 1], np.inf)  # one ulp
    getattr(b, name)[4, 0] += 1.0
    assert a.first_difference(b) == (name, 3) and not a.equals(b)
    # -0.0 and 0.0 are different bits; NaN equals NaN of the same bits.
    c, d = plan(), plan()
    getattr(c, name)[0, 0], getattr(d, name)[0, 0] = 0.0, -0.0
    assert c.first_difference(d) == (name, 0)
    getattr(c, name)[0, 0] = getattr(d, name)[0, 0] = np.nan
    assert c.first_difference(d) is None


def test_arrays_of_other_shapes_differ_at_tick_zero_and_gains_at_minus_one():
    a, b = plan(ticks=5), plan(ticks=5)
    b.qd_ref = b.qd_ref[:4]
    assert a.first_difference(b) == ("qd_ref", 0)
    for gain in ("kp", "kd"):
        c, d = plan(), plan()
        getattr(d, gain)[1] = np.nextafter(getattr(d, gain)[1], 0)
        assert c.first_difference(d) == (gain, -1)
        e = plan()
        setattr(e, gain, getattr(e, gain)[:1])
        assert c.first_difference(e) == (gain, -1)
    c, d = plan(), plan()
    d.kd[0] += 1.0
    d.kp[0] += 1.0
    assert c.first_difference(d) == ("kp", -1)  # kp before kd


def test_a_record_is_allocated_once_for_every_tick_and_counts_what_was_played():
    p, d = plan(ticks=5), path(ticks=5)
    asked = []

    def allocator(shape, dtype):
        asked.append((shape, np.dtype(dtype)))
        return np.full(shape, 7, dtype=dtype)

    record = Record.allocate(p, d, allocator=allocator)
    f8, i8 = np.dtype(np.float64), np.dtype(np.int64)
    assert asked == [((5, 2), f8), ((5, 2), f8), ((5, 2), f8), ((5,), i8), ((5,), i8),
                     ((5,), i8), ((5,), np.dtype(np.bool_)), ((1,), i8)]
    assert record.plan is p and record.desired is d
    assert record.ticks_done == 7  # the allocator's: progress is the record's first row count
    fresh = Record.allocate(p, d)
    assert fresh.ticks_done == 0 and not fresh.q.any() and fresh.progress.dtype == np.int64
    assert not fresh.aborted and fresh.abort_reason is None and fresh.missed_replies == 0
    assert not fresh.interrupted and fresh.extra == {}


def test_a_record_is_complete_only_with_every_tick_and_no_abort_nor_interruption():
    assert played(5).complete
    assert not played(4).complete
    aborted = played(5)
    aborted.aborted = True
    assert not aborted.complete
    interrupted = played(5)
    interrupted.interrupted = True
    assert not interrupted.complete


def test_errors_are_over_the_ticks_played_only():
    record = played(3, error=0.02)
    record.q[3:] = 100.0  # beyond the ticks played: not the record's
    assert record.error.shape == (3, 2)
    np.testing.assert_allclose(record.error, 0.02, rtol=0, atol=1e-15)
    record.q[1, 1] = record.desired.q[1, 1] + 0.05
    assert record.max_error() == pytest.approx([0.02, 0.05], rel=1e-12)
    assert record.rms_error() == pytest.approx(
        [0.02, math.sqrt((0.02**2 * 2 + 0.05**2) / 3)], rel=1e-12)


def test_a_record_that_played_nothing_has_no_error_but_nan():
    record = played(0)
    assert np.isnan(record.max_error()).all() and record.max_error().shape == (2,)
    assert np.isnan(record.rms_error()).all() and record.rms_error().shape == (2,)
    assert record.lateness_percentiles() == {
        "lateness_p50_ns": 0, "lateness_p99_ns": 0, "lateness_max_ns": 0}


def test_overruns_and_lateness_count_the_ticks_played():
    record = played(4, ticks=5)
    record.overrun[:] = [True, False, True, False, True]  # the last not played
    record.lateness_ns[:] = [100, 300, 200, 1000, 99_999]
    assert record.overruns() == 2
    late = record.lateness_percentiles()
    assert late == {"lateness_p50_ns": 250, "lateness_p99_ns": int(np.percentile(
        [100, 300, 200, 1000], 99)), "lateness_max_ns": 1000}
    assert all(type(v) is int for v in late.values())


def summary_of(record: Record, tolerance: float = 0.015) -> TrialSummary:
    return TrialSummary.of(record, run_id="r", arm="arm1", trial=3, law="mac",
                           tolerance=tolerance)


def test_a_summary_says_what_the_trial_was_and_how_it_went():
    record = played(5, error=0.01)
    record.missed_replies = 4
    record.overrun[1] = True
    record.lateness_ns[:] = [0, 5, 10, 15, 20]
    s = summary_of(record)
    assert (s.run_id, s.arm, s.trial, s.law, s.ticks) == ("r", "arm1", 3, "mac", 5)
    assert s.max_error == pytest.approx([0.01, 0.01]) and s.rms_error == pytest.approx([0.01] * 2)
    assert all(type(x) is float for x in s.max_error + s.rms_error)
    assert s.converged is True and s.aborted is False and s.abort_reason is None
    assert s.overruns == 1 and s.missed_replies == 4 and type(s.missed_replies) is int
    assert (s.lateness_p50_ns, s.lateness_p99_ns, s.lateness_max_ns) == (10, 19, 20)
    assert s.interrupted is ABSENT and s.tool_error_mm is ABSENT


@pytest.mark.parametrize(("change", "converged"), [
    ("none", True), ("at the tolerance", True), ("over it", False), ("aborted", False),
    ("cut short", False), ("interrupted", False),
])
def test_converged_means_complete_and_within_the_tolerance_on_every_joint(change, converged):
    record = played(4 if change == "cut short" else 5, error=0.01)
    tolerance = 0.015
    if change == "at the tolerance":
        tolerance = float(record.max_error().max())
    elif change == "over it":
        record.q[2, 1] -= 0.02
    elif change == "aborted":
        record.aborted, record.abort_reason = True, "tick 2: torque limit"
    elif change == "interrupted":
        record.interrupted = True
    s = summary_of(record, tolerance)
    assert s.converged is converged
    assert s.aborted is (change == "aborted")
    assert s.abort_reason == ("tick 2: torque limit" if change == "aborted" else None)


def test_a_summary_as_json_leaves_out_what_it_does_not_have_and_reads_back():
    s = summary_of(played(5))
    data = s.to_dict()
    assert "interrupted" not in data and "plan_source" not in data
    assert list(data) == [f.name for f in dataclasses.fields(TrialSummary) if f.name in data]
    assert TrialSummary.from_dict(data) == s
    s.interrupted = True
    s.tool_error_mm = None  # a value, even None, is kept
    data = s.to_dict()
    assert data["interrupted"] is True and data["tool_error_mm"] is None
    assert TrialSummary.from_dict(data) == s


def test_a_summary_message_missing_a_field_or_not_an_object_is_refused_naming_it():
    data = summary_of(played(5)).to_dict()
    del data["ticks"]
    with pytest.raises(ValueError, match="ticks"):
        TrialSummary.from_dict(data)
    with pytest.raises(ValueError, match="malc.TrialSummary message is a list, not an object"):
        TrialSummary.from_dict([])  # type: ignore[arg-type]
    later = {**summary_of(played(5)).to_dict(), "a_later_field": 1}
    assert TrialSummary.from_dict(later) == summary_of(played(5))  # a later malc's: ignored


def test_the_summary_schema_is_generated_from_its_fields():
    schema = TrialSummary.json_schema()
    assert set(schema["properties"]) == {f.name for f in dataclasses.fields(TrialSummary)}
    assert "interrupted" not in schema["required"] and "ticks" in schema["required"]
    assert TrialSummary.schema_text().startswith("{")
    assert TrialSummary.SCHEMA_NAME == "malc.TrialSummary"
    assert repr(ABSENT) == "ABSENT"
