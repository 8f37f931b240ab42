"""Run ``malc`` with the instruments a fault test needs and malc itself must not have.

    python tests/helpers/fault_probe.py REPORT.json run CONFIG --fast ...

The probe runs ``runtime.cli.main`` in this process, after patching three things:

- the plant, observed directly and never through malc: every physics step of the PyBullet arm
  (the sim driver's, or the one behind the emulated CAN motors or CiA 402 drives) is watched,
  so the report has the arm's joint speeds when the driver's ``_disable`` hook begins
  (``plant.at_release``: every joint, whether or not its motor was still driven), when each
  signal or fault was delivered and the fastest each joint moved after it (``plant.at_event``:
  ``speed``, ``max_after``), and after the first of them (``plant.max_after``); the release
  also has the speeds one physics step earlier (``speed_step_before``: a driver reads the
  state of the step before its last command, a CiA 402 drive's TPDO one SYNC old); and, per
  motor still in motor mode (every CiA 402 drive still powered) at the release (``released``,
  ``by: host``), and a motor its own firmware fault let go (``by: firmware fault``; a CiA 402
  drive at the end of its fault reaction: ``by: drive fault``), whatever the host does;
- which phase the sequencer is in (``reset``, ``settle``, ``trial``, ``learning``, ``brake``,
  ``end``: the run's last stop), and which trial, by wrapping its methods, and how many commands
  each phase has written so far (in all, and in the present trial);
- faults delivered at a phase and command count, from the ``MALC_PROBE`` environment variable
  (JSON), each at ``{"phase": ..., "after": N}`` (N commands written in that phase; with
  ``"trial": K``, in that phase of trial K): ``{"signals": {..., "count": 2, "gap": 40,
  "signum": 2}, "kill_writer": {...}, "silence": {..., "motor": 2}, "error": {..., "motor": 1,
  "code": 2}, "folder": {..., "do": "readonly" | "remove"}, "disable_fault": "why"}``.
  ``silence`` and ``error`` act on the emulated motor (mit-can: ``set_silent``, ``set_error``,
  the firmware's error code; cia402-can: ``set_silent``, ``set_fault`` with the CiA 402 error
  code). ``disable_fault``: the run's closing ``disable()`` disables, then raises
  ``DriverFault(why)``, as motors that do not acknowledge it would. Signals are real ones
  (``os.kill`` of this process), so they reach malc's own handlers; ``gap`` is counted in
  commands written after the first signal, whatever the phase.

At exit it writes REPORT.json: ``released``, ``plant``, ``events`` (what the probe did, and
when) and the exit code.

    python tests/helpers/fault_probe.py --batch CASES.json

plays several cases in this one process, one after the other, to spare each its interpreter's
start-up and imports: ``CASES.json`` lists ``{"report", "argv", "plan", "stdout", "stderr"}``,
each case a whole ``malc run`` as above, with its plan, its own report, and file descriptors 1
and 2 (its log writer's too) on its own files while it runs. The patches are installed once and
read the present case's state.
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import sys
import time

import orjson


class Case:
    """One case's plan and what the probe has seen and done in it so far."""

    def __init__(self, report_path: str, plan: dict) -> None:
        self.report_path = report_path
        self.plan = plan
        self.report: dict = {"released": [], "events": [], "exit_code": None,
                             "plant": {"at_release": None, "at_event": [], "max_after": None}}
        self.phase: list[str] = ["start"]
        self.trial = [-1]  # the trial being played or last played
        self.writes: dict[str, int] = {}  # commands written per phase, in all
        self.in_trial: dict[tuple[int, str], int] = {}  # per (trial, phase)
        self.total = [0]
        self.arm: list = [None]  # the PyBullet arm stepped last: the plant
        self.step_before: list = [None]  # its joint speeds before its last step
        self.probe: dict = {}
        self.sent: dict = {"signals": 0}
        self.saved = False

    def save(self) -> None:
        if not self.saved:
            self.saved = True
            with open(self.report_path, "wb") as stream:
                stream.write(orjson.dumps(self.report, option=orjson.OPT_SERIALIZE_NUMPY))


CASE: list[Case] = []  # the case being played


def main() -> int:
    if sys.argv[1] == "--batch":
        return batch(sys.argv[2])
    install()
    case = Case(sys.argv[1], orjson.loads(os.environ.get("MALC_PROBE", "{}")))
    CASE[:] = [case]
    atexit.register(case.save)
    from runtime.cli import main as malc_main

    code = malc_main(sys.argv[2:])
    case.report["exit_code"] = code
    return code


def batch(path: str) -> int:
    """Play every case of ``path`` (module docstring), each with fds 1 and 2 on its files."""
    cases = orjson.loads(open(path, "rb").read())
    install()
    from runtime.cli import main as malc_main

    saved = (os.dup(1), os.dup(2))
    for spec in cases:
        case = Case(spec["report"], spec["plan"])
        CASE[:] = [case]
        out = os.open(spec["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        err = os.open(spec["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(out, 1)
        os.dup2(err, 2)
        try:
            case.report["exit_code"] = malc_main(spec["argv"])
        except SystemExit as exc:
            case.report["exit_code"] = exc.code
        except BaseException:  # noqa: BLE001 - the case's report says so; the next case runs
            import traceback

            traceback.print_exc()
            case.report["exit_code"] = "exception"
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(out)
            os.close(err)
            case.save()
    return 0


def install() -> None:
    """Patch malc's and the plants' classes once; every patch reads ``CASE[0]``."""

    from drivers.base import Driver
    from drivers.sim.physics import PyBulletArm
    from runtime.control.sequencer import Sequencer
    from runtime.control.settle import Settle
    from runtime.control.stop import Stop

    def current() -> str:
        """The phase a command belongs to: the innermost, but anything of the run's last stop
        is ``end``."""
        stack = CASE[0].phase
        return "end" if "end" in stack else stack[-1]

    def plant_speed() -> list[float] | None:
        return None if CASE[0].arm[0] is None else [abs(float(x)) for x in CASE[0].arm[0]._qd]

    def event(what: str, **extra: object) -> None:
        case = CASE[0]
        case.report["events"].append({"what": what, "phase": current(),
                                      "trial": case.trial[0], "write": case.total[0],
                                      "time": time.monotonic(), **extra})
        speed = plant_speed()
        CASE[0].report["plant"]["at_event"].append(
            {"what": what, "speed": speed, "max_after": None if speed is None else list(speed)})
        if CASE[0].report["plant"]["max_after"] is None and speed is not None:
            CASE[0].report["plant"]["max_after"] = list(speed)

    step = PyBulletArm.step

    def watched_step(self, *command):
        CASE[0].step_before[0] = [abs(float(x)) for x in self._qd]
        step(self, *command)
        CASE[0].arm[0] = self
        plant = CASE[0].report["plant"]
        for fastest in [plant["max_after"]] + [e["max_after"] for e in plant["at_event"]]:
            if fastest is not None:
                for j, v in enumerate(self._qd):
                    fastest[j] = max(fastest[j], abs(float(v)))

    PyBulletArm.step = watched_step

    def in_phase(name: str, owner: type, method_name: str) -> None:
        method = getattr(owner, method_name)

        def wrapped(self, *args, **kwargs):
            CASE[0].phase.append(name)
            if name == "trial":
                CASE[0].trial[0] = int(args[1]) if len(args) > 1 else int(kwargs["trial"])
            try:
                return method(self, *args, **kwargs)
            finally:
                CASE[0].phase.pop()

        setattr(owner, method_name, wrapped)

    in_phase("reset", Sequencer, "reset")
    in_phase("settle", Settle, "settle")
    in_phase("trial", Sequencer, "play_trial")
    in_phase("brake", Stop, "brake_and_hold")
    in_phase("end", Sequencer, "_end_of_run")

    init = Sequencer.__init__

    def sequencer_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        CASE[0].probe["sequencer"] = self
        for task in self.tasks.values():  # each task's learner, which its guard decides through
            task.learner = LearningPhase(task.learner)
            task.guard.learner = task.learner

    class LearningPhase:
        """The run's learner, with its update marked as the ``learning`` phase."""

        def __init__(self, learner):
            self._learner = learner

        def __getattr__(self, name):
            return getattr(self._learner, name)

        def update(self, record, *args, **kwargs):
            CASE[0].phase.append("learning")
            fire("learning")
            try:
                return self._learner.update(record, *args, **kwargs)
            finally:
                CASE[0].phase.pop()

    Sequencer.__init__ = sequencer_init

    def signals() -> dict | None:
        return CASE[0].plan.get("signals")

    def due(spec: dict | None, where: str) -> bool:
        if not spec or spec.get("phase") != where:
            return False
        if "trial" in spec:
            return CASE[0].trial[0] == spec["trial"] and CASE[0].in_trial.get(
                (CASE[0].trial[0], where), 0) >= spec.get("after", 0)
        return CASE[0].writes.get(where, 0) >= spec.get("after", 0)

    def emulators() -> list:
        driver = CASE[0].probe["sequencer"].driver
        return [e for e in driver.emulators if e is not None]

    def fire(where: str) -> None:
        if signals() and CASE[0].sent["signals"] == 0 and due(signals(), where):
            send_signal()
        kill = CASE[0].plan.get("kill_writer")
        if kill and not CASE[0].probe.get("killed") and due(kill, where):
            logger = CASE[0].probe["sequencer"].logger
            os.kill(logger.writer_pid, signal.SIGKILL)
            CASE[0].probe["killed"] = True
            event("writer killed", pid=logger.writer_pid)
            # A lockstep trial has no real time: on a loaded host it could end before the
            # kernel has closed the dead writer's pipe and the watch thread has run. Wait for
            # the logger to notice (a realtime test bounds how long that takes), so that what
            # is tested is what the run does with the fault, in the trial that met it.
            deadline = time.monotonic() + 5.0
            while logger.fault is None and time.monotonic() < deadline:
                time.sleep(0.001)
        folder = CASE[0].plan.get("folder")
        if folder and not CASE[0].probe.get("folder_done") and due(folder, where):
            run_dir = CASE[0].probe["sequencer"].logger.run_dir
            if folder["do"] == "readonly":
                os.chmod(run_dir, 0o555)
            else:
                shutil.rmtree(run_dir)
            CASE[0].probe["folder_done"] = True
            event(f"folder {folder['do']}", tick=CASE[0].writes.get(where, 0))
        silence = CASE[0].plan.get("silence")
        if silence and not CASE[0].probe.get("silenced") and due(silence, where):
            for emulator in emulators():
                if silence["motor"] in _ids(emulator):
                    emulator.set_silent(silence["motor"])
            CASE[0].probe["silenced"] = True
            event("motor silenced", motor=silence["motor"])
        error = CASE[0].plan.get("error")
        if error and not CASE[0].probe.get("errored") and due(error, where):
            for emulator in emulators():
                if error["motor"] not in _ids(emulator):
                    continue
                if hasattr(emulator, "set_error"):
                    emulator.set_error(error["motor"], error["code"])
                else:
                    emulator.set_fault(error["motor"], error["code"])
            CASE[0].probe["errored"] = True
            event("motor error", motor=error["motor"], code=error["code"])

    def send_signal() -> None:
        CASE[0].sent["signals"] += 1
        CASE[0].sent["at"] = CASE[0].total[0]
        event("signal", signum=signals().get("signum", 2), count=CASE[0].sent["signals"])
        os.kill(os.getpid(), signals().get("signum", 2))

    write = Driver.send

    def counting_write(self, *command):
        where = current()
        CASE[0].writes[where] = CASE[0].writes.get(where, 0) + 1
        key = (CASE[0].trial[0], where)
        CASE[0].in_trial[key] = CASE[0].in_trial.get(key, 0) + 1
        CASE[0].total[0] += 1
        fire(where)
        if signals() and 0 < CASE[0].sent["signals"] < signals().get("count", 1):
            if CASE[0].total[0] - CASE[0].sent["at"] >= signals().get("gap", 40):
                send_signal()
        return write(self, *command)

    Driver.send = counting_write

    from drivers.errors import DriverFault

    disable_then = Driver.disable

    def failing_disable(self):
        disable_then(self)
        if "disable_fault" in CASE[0].plan:
            event("disable fault")
            raise DriverFault(CASE[0].plan["disable_fault"])

    Driver.disable = failing_disable

    def plant_at_release(driver: str) -> None:
        if CASE[0].report["plant"]["at_release"] is None and CASE[0].arm[0] is not None:
            CASE[0].report["plant"]["at_release"] = {
                "driver": driver, "phase": CASE[0].phase[-1],
                "speed": plant_speed(), "speed_step_before": CASE[0].step_before[0],
                "q": [float(x) for x in CASE[0].arm[0]._q]}

    from drivers.sim.driver import SimDriver

    disable = SimDriver._disable

    def sim_disable(self):
        if self.arm is not None and not getattr(self, "_probe_released", False):
            self._probe_released = True
            CASE[0].arm[0] = self.arm
            plant_at_release("sim")
            CASE[0].report["released"].append({
                "driver": "sim", "phase": CASE[0].phase[-1],
                "speed": [abs(float(x)) for x in self.arm._qd],
                "q": [float(x) for x in self.arm._q],
            })
        return disable(self)

    SimDriver._disable = sim_disable

    from drivers.can import emulator as emu
    from drivers.can.driver import MitCanDriver

    can_disable = MitCanDriver._disable

    def mit_can_disable(self):
        # The release begins with the first frame of the disable (damping, then exit): the
        # plant's state then is what the host let go of.
        emulator = self.emulator
        if emulator is not None and not getattr(self, "_probe_released", False):
            self._probe_released = True
            plant_at_release("mit-can")
            _, qd, _ = emulator.plant_state()
            for j, motor_id in enumerate(emulator.motor_ids):
                if emulator.motor_mode[j]:
                    CASE[0].report["released"].append({
                        "driver": "mit-can", "phase": CASE[0].phase[-1], "motor": motor_id,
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
                CASE[0].report["released"].append({
                    "driver": "mit-can", "phase": CASE[0].phase[-1], "motor": self.motor_ids[j],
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
            plant_at_release("cia402-can")
            _, qd, _ = buses[0].arm.joint_state()
            for bus in buses:
                for k, drive in enumerate(bus.drives):
                    j = bus.plant.joints.start + k
                    if drive.state in POWERED:
                        CASE[0].report["released"].append({
                            "driver": "cia402-can", "phase": CASE[0].phase[-1],
                            "motor": drive.node_id,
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
            CASE[0].report["released"].append({
                "driver": "cia402-can", "phase": CASE[0].phase[-1], "motor": self.node_id,
                "by": "drive fault", "speed": abs(float(qd_m)),
            })

    cia402_drive.EmulatedDrive.end_stops = drive_end_stops



def _ids(emulator: object) -> list[int]:
    """The motor ids (mit-can) or node ids (CiA 402) an emulated bus answers for."""
    ids = getattr(emulator, "motor_ids", None)
    if ids is not None:
        return list(ids)
    return [drive.node_id for drive in emulator.drives]  # type: ignore[attr-defined]


if __name__ == "__main__":
    sys.exit(main())
