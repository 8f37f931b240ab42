"""``malc bench``'s verdicts: each figure with a target judged, the host blamed only on evidence."""

from __future__ import annotations

from runtime.bench.suite import TARGETS, verdicts
from runtime.cli.bench import format_verdicts


def results(sim_p99: float, bare_p99: float, sim_overruns: int = 0) -> dict:
    return {
        "quick": True,
        "tick_cost": {"ticks": 3000, "runtime_per_tick_us": 2.1, "sim_per_tick_us": 24.0},
        "lockstep": {"ratio_vs_bare_impedance": 0.91, "ratio_vs_step_only": 0.33},
        "loop": {"sim": {"lateness_p99_us": sim_p99, "overruns": sim_overruns},
                 "bare": {"lateness_p99_us": bare_p99, "overruns": 0}},
    }


def by_key(found: list[dict]) -> dict[str, dict]:
    return {f"{v['section']}.{v['key']}": v for v in found}


def test_each_figure_that_ran_is_judged_against_its_target():
    found = by_key(verdicts(results(sim_p99=0.05, bare_p99=0.05)))
    # Sections that did not run (logging, status, can) have no verdict.
    assert set(found) == {"tick_cost.runtime_per_tick_us", "lockstep.ratio_vs_bare_impedance",
                          "lockstep.ratio_vs_step_only", "loop.sim.lateness_p99_us",
                          "loop.sim.overruns"}
    assert found["tick_cost.runtime_per_tick_us"]["met"]
    assert found["lockstep.ratio_vs_bare_impedance"]["met"]
    assert not found["lockstep.ratio_vs_step_only"]["met"]
    assert found["lockstep.ratio_vs_step_only"]["note"] == ""  # no bare figure to blame
    assert found["loop.sim.lateness_p99_us"]["target"] == "< 20"


def test_a_missed_real_time_target_blames_the_host_only_when_the_bare_loop_misses_too():
    host = by_key(verdicts(results(sim_p99=900.0, bare_p99=850.0)))["loop.sim.lateness_p99_us"]
    assert not host["met"] and "bare loop" in host["note"] and "850" in host["note"]
    malc = by_key(verdicts(results(sim_p99=900.0, bare_p99=0.05)))["loop.sim.lateness_p99_us"]
    assert not malc["met"] and malc["note"] == ""
    overruns = by_key(verdicts(results(0.05, 0.05, sim_overruns=3)))["loop.sim.overruns"]
    assert not overruns["met"]


def test_the_verdict_table_shows_target_measured_value_and_verdict():
    text = format_verdicts(verdicts(results(sim_p99=900.0, bare_p99=850.0)))
    lines = text.splitlines()
    assert lines[0] == "verdicts:"
    row = next(line for line in lines if line.strip().startswith("real-time loop lateness p99"))
    assert "< 20 us" in row and "900 us" in row and "NOT MET: the bare loop" in row
    row = next(line for line in lines if line.strip().startswith("runtime's own work"))
    assert row.endswith("met") and "2.1 us" in row


def test_every_target_names_a_figure_the_bench_reports():
    sections = {"tick_cost", "lockstep", "loop", "logging", "status", "cell", "can", "can_process",
                "tick_cost_7", "lockstep_7", "learning_update_7"}
    assert {t.section for t in TARGETS} <= sections
    assert all(t.op in ("<", "<=", ">=") for t in TARGETS)
