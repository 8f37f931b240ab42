"""``malc record CONFIG OUT``: hold the arm free while a person moves it, and write the motion.

The arm of CONFIG is held with zero stiffness and its gravity compensated
(``runtime.control.freedrive``), on a driver that says it can (``hand_guiding``: the sim, the
MIT motors with ``kp = kd = 0``, CiA 402 drives in torque mode); every tick's joint positions go
to OUT, a ``.csv`` or an ``.mcap`` file (``runtime.logs.recording``), which a config then names
as its task (``task.kind = "recorded"``, ``task.recorded.file``).

The recording ends after ``--duration`` seconds (exit 0), on Ctrl-C or SIGTERM (exit 130, the
file complete), or at a limit (exit 3: the position window, the speed or the torque limit,
the file kept up to the offending sample). Every way out brakes the arm to rest and holds it
there before the motors are released, as a run does (``runtime.control.stop``).

On the simulated arm a person is a script (``driver.sim.hand``, ``drivers/sim/hand.py``) or,
with ``--gui``, the mouse.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import textwrap
from pathlib import Path

import numpy as np

from drivers import get_driver
from runtime.config import RunConfig, load_config
from runtime.errors import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_SAFETY,
    BadInput,
    MalcError,
)

EPILOG = """\
OUT is a .csv (time in s, then a column per joint in rad) or an .mcap file
(foxglove.JointStates on /joint_states); a config uses it as its task with
task.kind = "recorded" and task.recorded.file = OUT.

examples:
  malc record my-arm.toml demo.csv               hold free until Ctrl-C, in real time
  malc record my-arm.toml demo.mcap --duration 20
  malc record my-arm.toml demo.csv --gui         the sim: drag the arm with the mouse
  malc record hand.toml demo.csv --fast --duration 6
                                                 the sim led by a script (driver.sim.hand)

exit 0 after --duration, 130 on Ctrl-C/SIGTERM (the file complete), 2 for bad input
(a driver that cannot hold the arm free: its capabilities say so), 3 at a limit
"""


DESCRIPTION = textwrap.fill(
    "Hold CONFIG's arm with zero stiffness and its gravity compensated, so that a person can "
    "move it by hand, and write every tick's joint positions to OUT: a demonstrated path for "
    "task.kind = \"recorded\".", width=80)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc record``'s arguments."""
    parser.add_argument("config", metavar="CONFIG", help="TOML file or packaged config name")
    parser.add_argument("out", metavar="OUT", help="the recording to write: a .csv or .mcap")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S seconds (default: at Ctrl-C or SIGTERM)")
    parser.add_argument("--damping", type=float, default=0.0, metavar="KD",
                        help="the motors' damping while held, N m s/rad on every joint "
                        "(default 0: as free as the arm goes)")
    parser.add_argument("--driver", help="driver: sim, mit-can, or a plug-in's")
    parser.add_argument("--fast", action="store_true",
                        help="lockstep clock (a scripted hand only; needs --duration)")
    parser.add_argument("--gui", action="store_true", help="open the PyBullet window (sim)")


def configure(args: argparse.Namespace) -> RunConfig:
    """CONFIG with the command line's overrides."""
    config = load_config(args.config)
    changes: dict[str, object] = {}
    if args.driver:
        get_driver(args.driver)
        changes["driver.name"] = args.driver
    if args.fast:
        changes["loop.clock"] = "lockstep"
    return config.replace(**changes) if changes else config


def main(args: argparse.Namespace) -> int:
    from runtime.arm.models import full_model
    from runtime.cli.run import install_signal_handlers
    from runtime.control.freedrive import FreeDrive
    from runtime.control.hardware import build_driver
    from runtime.control.loop import LockstepClock, Loop, RealTimeClock, StopFlag
    from runtime.control.player import Player
    from runtime.control.safety import SafetyMonitor
    from runtime.control.settle import Settle
    from runtime.control.stop import Stop
    from runtime.logs.recording import RecordingWriter

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise BadInput(f"--duration: must be a positive number of seconds, got {args.duration}")
    config = configure(args)
    if config.loop.clock == "lockstep" and args.duration is None:
        raise BadInput("--fast: a lockstep recording never waits for a person; give --duration "
                       "(with a scripted hand, driver.sim.hand)")
    n = config.joints
    damping = np.broadcast_to(np.asarray(args.damping, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(damping) & (damping >= 0)):
        raise BadInput(f"--damping: must be >= 0 N m s/rad, got {args.damping}")
    driver = build_driver(config, gui=args.gui)
    if not driver.capabilities().hand_guiding:
        raise BadInput(f"driver {config.driver.name!r} cannot hold the arm with zero stiffness and "
                       "gravity compensation (its capabilities say no hand_guiding)")
    model = full_model(config)
    zeros = np.zeros((1, n))

    def gravity(q: np.ndarray) -> np.ndarray:
        torque: np.ndarray = model.inverse_dynamics(q[None, :], zeros, zeros)[0]
        return torque

    out = Path(args.out).expanduser()
    writer = RecordingWriter(out, list(config.arm.joints), {
        "arm": config.arm.name, "joint_names": ",".join(config.arm.joints),
        "rate_hz": repr(config.loop.rate_hz), "driver": config.driver.name})
    stop = StopFlag()
    rate = config.loop.rate_hz
    clock = (RealTimeClock(config.loop.spin_us * 1000) if config.loop.clock == "realtime"
             else LockstepClock())
    loop = Loop(driver, clock, round(1e9 / rate), overrun_budget=config.loop.overrun_budget,
                stop=stop, hold_gains=(np.asarray(config.reset.kp, float),
                                       np.asarray(config.reset.kd, float)))
    limits = driver.limits
    safety = SafetyMonitor(limits, envelope=math.inf, torque_margin=config.safety.torque_margin,
                           joint_names=driver.joint_names)
    ticks = None if args.duration is None else max(1, round(args.duration * rate))
    how = f"for {args.duration:g} s" if ticks is not None else "until Ctrl-C"
    clock_name = "real time" if config.loop.clock == "realtime" else "lockstep"
    print(f"malc record: arm {config.arm.name} ({n} joints), driver {config.driver.name}, "
          f"{clock_name} at {rate:g} Hz: held with zero stiffness, gravity compensated by the "
          f"{config.model.kind} model; move the arm; recording {how} to {out}", file=sys.stderr)
    install_signal_handlers(stop)
    result = None
    brake = None
    moved = False
    try:
        with driver:
            driver.enable()
            moved = True
            free = FreeDrive(driver, loop, gravity, damping, safety)
            player = Player(config, driver, loop, lambda text: print(f"malc: {text}",
                                                                      file=sys.stderr))
            with player.section() as report:
                player.realtime_notice(report)
                result = free.run(writer.append, ticks)
            here = player.current_state().q.copy()
            settle = Settle(config, player, here, SafetyMonitor(
                limits, envelope=math.radians(config.safety.reset_envelope_deg),
                torque_margin=config.safety.torque_margin, joint_names=driver.joint_names),
                model)
            brake = Stop(config, player, settle).brake_and_hold(
                result.reason or "end of recording")
            driver.disable()
    except MalcError as exc:
        writer.abandon()
        if not moved and exc.exit_code == EXIT_BAD_INPUT:
            writer.part.unlink(missing_ok=True)  # nothing recorded, nothing moved: bad input
            raise
        print(f"malc: aborted: {exc}; the rows so far are in {writer.part}", file=sys.stderr)
        return EXIT_SAFETY
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if writer.rows == 0:
        writer.abandon()
        writer.part.unlink(missing_ok=True)
        print("malc record: nothing recorded", file=sys.stderr)
        return EXIT_SAFETY if result.aborted else EXIT_INTERRUPTED
    path = writer.close()
    seconds = writer.rows / rate
    rest = "at rest" if brake is not None and brake.at_rest else "NOT at rest"
    print(f"malc record: {seconds:.3f} s, {writer.rows} samples of {n} joints in {path}; the arm "
          f"held and released {rest}", file=sys.stderr)
    if result.aborted:
        print(f"malc: aborted: {result.reason}", file=sys.stderr)
        return EXIT_SAFETY
    if result.interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK
