"""Run ``malc`` with the instruments a fault test needs and malc itself must not have.

    python tests/helpers/fault_probe.py REPORT.json run CONFIG --fast ...

The probe runs ``runtime.cli.main`` in this process, after patching three things:

- what the arm is doing when it is let go, measured on the plant, not by malc: the joint
  speeds of the PyBullet arm (sim) or of the emulator's plant (CAN) when the driver's
  ``_disable`` hook begins, for every motor still in motor mode (every CiA 402 drive still
  powered); and on the emulator a motor its own firmware fault lets go (``by: firmware fault``;
  a CiA 402 drive at the end of its fault reaction: ``by: drive fault``), whatever the host
  does;
- which phase the sequencer is in (``reset``, ``settle``, ``trial``, ``learning``, ``brake``),
  by wrapping its methods, and how many commands each phase has written so far;
- faults delivered at a phase and command count, from the ``MALC_PROBE`` environment variable
  (JSON): ``{"signals": {"phase": "trial", "after": 300, "count": 2, "gap": 40, "signum": 2},
  "kill_writer": {"phase": "trial", "after": 300}, "silence": {"phase": "trial", "after": 300,
  "motor": 2}, "folder": {"phase": "trial", "after": 300, "do": "readonly" | "remove"},
  "disable_fault": "why"}`` (the run's closing ``disable()`` disables, then raises
  ``DriverFault(why)``, as motors that do not acknowledge it would).
  Signals are real ones (``os.kill`` of this process), so they reach malc's own handlers;
  ``gap`` is counted in commands written after the first signal, whatever the phase.

At exit it writes REPORT.json: ``released`` (one entry per release: driver, motor or joints,
speeds in rad/s, the phase), ``events`` (what the probe did, and when), and the exit code.
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import sys
import time

import orjson


def main() -> int:
    report_path = sys.argv[1]
    argv = sys.argv[2:]
    plan = orjson.loads(os.environ.get("MALC_PROBE", "{}"))
    report: dict = {"released": [], "events": [], "exit_code": None}
    phase: list[str] = ["start"]
    writes: dict[str, int] = {}
    total = [0]

    def save() -> None:
        with open(report_path, "wb") as stream:
            stream.write(orjson.dumps(report, option=orjson.OPT_SERIALIZE_NUMPY))

    atexit.register(save)

    from drivers.base import Driver
    from runtime.control.sequencer import Sequencer
    from runtime.control.settle import Settle
    from runtime.control.stop import Stop

    def event(what: str, **extra: object) -> None:
        report["events"].append({"what": what, "phase": phase[-1], "write": total[0],
                                 "time": time.monotonic(), **extra})

    def in_phase(name: str, owner: type, method_name: str) -> None:
        method = getattr(owner, method_name)

        def wrapped(self, *args, **kwargs):
            phase.append(name)
            try:
                return method(self, *args, **kwargs)
            finally:
                phase.pop()

        setattr(owner, method_name, wrapped)

    in_phase("reset", Sequencer, "reset")
    in_phase("settle", Settle, "settle")
    in_phase("trial", Sequencer, "play_trial")
    in_phase("brake", Stop, "brake_and_hold")

    init = Sequencer.__init__

    def sequencer_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        probe["sequencer"] = self
        self.learner = LearningPhase(self.learner)
        if getattr(self, "guard", None) is not None:
            self.guard.learner = self.learner  # the guard decides the next plan through it

    class LearningPhase:
        """The run's learner, with its update marked as the ``learning`` phase."""

        def __init__(self, learner):
            self._learner = learner

        def __getattr__(self, name):
            return getattr(self._learner, name)

        def update(self, record):
            phase.append("learning")
            fire("learning")
            try:
                return self._learner.update(record)
            finally:
                phase.pop()

    Sequencer.__init__ = sequencer_init
    probe: dict = {}

    signals = plan.get("signals")
    sent = {"signals": 0}

    def due(spec: dict | None, where: str) -> bool:
        return bool(spec) and spec.get("phase") == where and writes.get(where, 0) >= spec.get(
            "after", 0)

    def fire(where: str) -> None:
        if signals and sent["signals"] == 0 and due(signals, where):
            send_signal()
        kill = plan.get("kill_writer")
        if kill and not probe.get("killed") and due(kill, where):
            logger = probe["sequencer"].logger
            os.kill(logger.writer_pid, signal.SIGKILL)
            probe["killed"] = True
            event("writer killed", pid=logger.writer_pid)
            # A lockstep trial has no real time: on a loaded host it could end before the
            # kernel has closed the dead writer's pipe and the watch thread has run. Wait for
            # the logger to notice (a realtime test bounds how long that takes), so that what
            # is tested is what the run does with the fault, in the trial that met it.
            deadline = time.monotonic() + 5.0
            while logger.fault is None and time.monotonic() < deadline:
                time.sleep(0.001)
        folder = plan.get("folder")
        if folder and not probe.get("folder_done") and due(folder, where):
            run_dir = probe["sequencer"].logger.run_dir
            if folder["do"] == "readonly":
                os.chmod(run_dir, 0o555)
            else:
                shutil.rmtree(run_dir)
            probe["folder_done"] = True
            event(f"folder {folder['do']}", tick=writes.get(where, 0))
        silence = plan.get("silence")
        if silence and not probe.get("silenced") and due(silence, where):
            probe["sequencer"].driver.emulator.set_silent(silence["motor"])
            probe["silenced"] = True
            event("motor silenced", motor=silence["motor"])

    def send_signal() -> None:
        sent["signals"] += 1
        sent["at"] = total[0]
        event("signal", signum=signals.get("signum", 2))
        os.kill(os.getpid(), signals.get("signum", 2))

    write = Driver.send

    def counting_write(self, *command):
        where = phase[-1]
        writes[where] = writes.get(where, 0) + 1
        total[0] += 1
        fire(where)
        if signals and 0 < sent["signals"] < signals.get("count", 1):
            if total[0] - sent["at"] >= signals.get("gap", 40):
                send_signal()
        return write(self, *command)

    Driver.send = counting_write

    if "disable_fault" in plan:
        from drivers.errors import DriverFault

        disable_then = Driver.disable

        def failing_disable(self):
            disable_then(self)
            event("disable fault")
            raise DriverFault(plan["disable_fault"])

        Driver.disable = failing_disable

    try:
        from drivers.sim.driver import SimDriver

        disable = SimDriver._disable

        def sim_disable(self):
            if self.arm is not None and not getattr(self, "_probe_released", False):
                self._probe_released = True
                report["released"].append({
                    "driver": "sim", "phase": phase[-1],
                    "speed": [abs(float(x)) for x in self.arm._qd],
                    "q": [float(x) for x in self.arm._q],
                })
            return disable(self)

        SimDriver._disable = sim_disable
    except ImportError:
        pass

    from drivers.can import emulator as emu
    from drivers.can.driver import MitCanDriver

    can_disable = MitCanDriver._disable

    def mit_can_disable(self):
        # The release begins with the first frame of the disable (damping, then exit): the
        # plant's state then is what the host let go of.
        emulator = self.emulator
        if emulator is not None and not getattr(self, "_probe_released", False):
            self._probe_released = True
            _, qd, _ = emulator.plant_state()
            for j, motor_id in enumerate(emulator.motor_ids):
                if emulator.motor_mode[j]:
                    report["released"].append({
                        "driver": "mit-can", "phase": phase[-1], "motor": motor_id,
                        "by": "host", "speed": abs(float(qd[j])),
                    })
        return can_disable(self)

    MitCanDriver._disable = mit_can_disable
    # Every plant step ends in _read_plant (alone, or in _advance), where a faulted controller
    # stops driving its motor.
    advance = emu.MotorEmulator._read_plant

    def emulator_advance(self):
        before = list(self.motor_mode)
        advance(self)
        for j, (was, now) in enumerate(zip(before, self.motor_mode, strict=True)):
            if was and not now:
                report["released"].append({
                    "driver": "mit-can", "phase": phase[-1], "motor": self.motor_ids[j],
                    "by": "firmware fault", "speed": abs(float(self._qd[j])),
                })

    emu.MotorEmulator._read_plant = emulator_advance

    from drivers.can.cia402 import drive as cia402_drive
    from drivers.can.cia402.driver import Cia402Driver
    from drivers.can.cia402.objects import POWERED

    cia402_disable = Cia402Driver._disable

    def cia402_driver_disable(self):
        # The release begins with the disable's first SYNC (the 402 quick stop or shutdown):
        # the shared arm's state then is what the host let go of, joint by joint, for every
        # drive whose power stage was still on.
        buses = [bus for bus in self.emulators if bus is not None]
        if buses and not getattr(self, "_probe_released", False) and self._cycling:
            self._probe_released = True
            _, qd, _ = buses[0].arm.joint_state()
            for bus in buses:
                for k, drive in enumerate(bus.drives):
                    j = bus.plant.joints.start + k
                    if drive.state in POWERED:
                        report["released"].append({
                            "driver": "cia402-can", "phase": phase[-1], "motor": drive.node_id,
                            "joint": j, "by": "host", "speed": abs(float(qd[j])),
                            "state": drive.state,
                        })
        return cia402_disable(self)

    Cia402Driver._disable = cia402_driver_disable
    end_stops = cia402_drive.EmulatedDrive.end_stops

    def drive_end_stops(self, qd_m, period):
        # A drive whose own fault reaction ends powers its motor off, whatever the host does.
        was = self.state
        end_stops(self, qd_m, period)
        if was in POWERED and self.state not in POWERED and self.state == "FAULT":
            report["released"].append({
                "driver": "cia402-can", "phase": phase[-1], "motor": self.node_id,
                "by": "drive fault", "speed": abs(float(qd_m)),
            })

    cia402_drive.EmulatedDrive.end_stops = drive_end_stops

    from runtime.cli import main as malc_main

    code = malc_main(argv)
    report["exit_code"] = code
    return code


if __name__ == "__main__":
    sys.exit(main())
