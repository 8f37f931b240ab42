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
    step_only = found["lockstep.ratio_vs_step_only"]
    assert not step_only["met"] and step_only["blame"] == "malc"  # nothing else to blame
    assert step_only["note"].startswith("the sim driver applies the motor's impedance law")
    assert found["loop.sim.lateness_p99_us"]["target"] == "< 20"


def test_a_missed_real_time_target_blames_the_host_only_when_the_bare_loop_misses_too():
    host = by_key(verdicts(results(sim_p99=900.0, bare_p99=850.0)))["loop.sim.lateness_p99_us"]
    assert not host["met"] and "bare loop" in host["note"] and "850" in host["note"]
    assert host["blame"] == "host"
    malc = by_key(verdicts(results(sim_p99=900.0, bare_p99=0.05)))["loop.sim.lateness_p99_us"]
    assert not malc["met"] and malc["blame"] == "malc"
    assert malc["note"] == ("the bare loop beside it met the target: the sim driver's tick made "
                            "it late")
    overruns = by_key(verdicts(results(0.05, 0.05, sim_overruns=3)))["loop.sim.overruns"]
    assert not overruns["met"]


def test_the_verdict_table_shows_target_measured_value_and_verdict():
    text = format_verdicts(verdicts(results(sim_p99=900.0, bare_p99=850.0)))
    lines = text.splitlines()
    assert lines[0] == "verdicts:"
    row = next(line for line in lines if line.strip().startswith("real-time loop lateness p99"))
    assert "< 20 us" in row and "900 us" in row and row.endswith("NOT MET (host)")
    row = next(line for line in lines if line.strip().startswith("runtime's own work"))
    assert row.endswith("met") and "2.1 us" in row
    # Every figure not met is explained after the table, one line each.
    assert "3 of 5 met:" in lines
    explained = [line for line in lines if line.startswith("  NOT MET (")]
    assert explained == [
        "  NOT MET (malc): lockstep ticks/s against bare stepSimulation alone: the sim driver "
        "applies the motor's impedance law at each physics substep (a state read and a torque "
        "write), which bare stepping does not; substeps = 1 halves the tick",
        "  NOT MET (host): real-time loop lateness p99, sim driver: the bare loop, which does "
        "nothing, misses it too (850 us): the host's stalls",
    ]


def test_a_figure_missed_on_a_busy_host_blames_the_host_with_its_load():
    busy = {**results(sim_p99=0.05, bare_p99=0.05),
            "host": {"cpus": 2, "load": {"tick_cost": 9.4, "lockstep": 1.0}}}
    busy["tick_cost"] = {**busy["tick_cost"], "runtime_per_tick_us": 21.0}
    found = by_key(verdicts(busy))
    tick = found["tick_cost.runtime_per_tick_us"]
    assert not tick["met"] and tick["blame"] == "host"
    assert tick["note"] == ("the host was busy: load average 9.4 on 2 CPUs while it ran (other "
                            "work took the CPU); measure again on a quiet host")
    # a quiet section's miss is malc's
    assert found["lockstep.ratio_vs_step_only"]["blame"] == "malc"


def test_every_target_says_what_in_malc_sets_it():
    assert all(t.why for t in TARGETS)


def test_every_target_names_a_figure_the_bench_reports():
    sections = {"tick_cost", "lockstep", "loop", "logging", "status", "cell", "can", "can_process",
                "tick_cost_7", "lockstep_7", "learning_update_7"}
    assert {t.section for t in TARGETS} <= sections
    assert all(t.op in ("<", "<=", ">=") for t in TARGETS)
