"""``malc bench``'s ``can_process`` section: the same motors in the driver's process and in a
process of their own, side by side, with the driver's own CPU per tick."""

from __future__ import annotations

import pytest

from runtime.bench.can_process import MODES, bench_can_process
from runtime.bench.suite import verdicts


def test_each_case_runs_in_and_out_of_process_and_a_driver_without_a_rig_is_skipped():
    # Normal scheduling (priority 0): a test takes no real-time priority from a shared host.
    result = bench_can_process(
        0.4, rounds=2, priority=0,
        cases=[("mit_2", "mit-can", (2,)), ("other", "no-such-driver", (2,))])
    mit = result["mit_2"]
    assert (mit["driver"], mit["buses"], mit["motors"]) == ("mit-can", [2], 2)
    for mode in MODES:
        side = mit[mode]
        assert side["ticks"] == 400  # two stretches of 0.2 s at 1 kHz
        rt, cpu = side["round_trip_us"], side["driver_cpu_per_tick_us"]
        assert 0 < rt["p50"] <= rt["p99"] <= rt["max"]
        # The driver's CPU for an exchange is part of its wall time, tick by tick.
        assert 0 < cpu["p50"] <= rt["p50"] and cpu["p99"] <= rt["p99"] and cpu["max"] <= rt["max"]
        assert 0 <= side["missed_fraction"] <= 1
        assert side["missed_fraction"] == round(side["missed_replies"] / (400 * 2), 6)
        assert side["emulator_cpu_per_tick_us"] > 0  # the motors did work somewhere
    assert mit["in_process"]["emulators"] == "threads of the driver's process"
    assert mit["own_process"]["emulators"] == mit["own_process_normal"]["emulators"] == (
        "normal scheduling")
    assert mit["bare"]["ticks"] == 400
    assert mit["bus_load_1mbit"] == {"min": 0.444, "max": 0.54}
    assert mit["p99_own_vs_in_process"] == round(
        mit["own_process"]["round_trip_us"]["p99"] / mit["in_process"]["round_trip_us"]["p99"], 3)
    assert result["other"] == {"driver": "no-such-driver", "skipped": (
        "no bench rig for driver 'no-such-driver' (runtime.bench.can_process.RIGS)")}
    assert len(result["load_average_before"]) == len(result["load_average_after"]) == 3
    judged = {v["key"]: v for v in verdicts({"can_process": result})}
    assert set(judged) == {"mit_2.own_process.round_trip_us.p99",
                           "mit_2.own_process.missed_fraction"}
    assert judged["mit_2.own_process.round_trip_us.p99"]["target"] == "< 600"


def test_two_cia402_axes_are_benched_in_and_out_of_process_on_their_own_bus_budget():
    """The CiA 402 rig: the cia402-can driver enabled on canopen LocalNode drives (in its
    process, then in their own), their TPDOs answering its SYNCs, and the bus load of a SYNC
    and each axis's RPDO1, TPDO1, TPDO2 and heartbeat (drivers/can/cia402/PROTOCOL.md's table:
    62.3 % and 75.1 % for two drives at 1 kHz), not an MIT motor's."""
    result = bench_can_process(0.4, rounds=2, priority=0, cases=[("cia402_2", "cia402-can", (2,))])
    axes = result["cia402_2"]
    assert (axes["driver"], axes["buses"], axes["motors"]) == ("cia402-can", [2], 2)
    assert axes["bus_load_1mbit"] == {"min": pytest.approx(0.623, abs=1e-3),
                                      "max": pytest.approx(0.751, abs=1e-3)}
    for mode in MODES:
        side = axes[mode]
        assert side["ticks"] == 400
        # The drives answered: fewer TPDO sets missed than asked for, the rest in time or late.
        assert side["missed_replies"] < 400 * 2
        assert side["emulator_cpu_per_tick_us"] > 0
    assert axes["in_process"]["emulators"] == "threads of the driver's process"
    assert axes["own_process"]["emulators"] == "normal scheduling"
    judged = {v["key"] for v in verdicts({"can_process": result})}
    assert judged == {"cia402_2.own_process.round_trip_us.p99",
                      "cia402_2.own_process.missed_fraction"}
