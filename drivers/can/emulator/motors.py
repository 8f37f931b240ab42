"""The MIT motor firmware's twin: one object per bus plays all of that bus's motors.

An arm whose motors sit on several buses has one ``MotorEmulator`` per bus in front of one
``SharedArm`` (``shared_arm``, ``bus_emulator_for``): each emulator drives a ``BusView`` of the
arm in its motors' terms, geared to the joints by the config's mapping the other way round
(``drivers.can.mapping``), and in lockstep the arm steps when every motor on every bus has its
tick's command.

``MotorEmulator`` listens on a python-can bus in its own thread and answers as the firmware of
PROTOCOL.md does:

- every 8-byte frame to one of its motor ids is answered with that motor's state, special frames
  included; frames of another length are ignored (no answer);
- commands are remembered in any mode and act only in motor mode (so entering motor mode after a
  stale command kicks, as on the real motors); entering and exiting motor mode are the special
  frames, exiting zeroes the command; the zero-position frame makes the present position read 0;
- in real time, a motor in motor mode whose last command is older than ``command_timeout_s``
  zeroes all five command values and stays in motor mode;
- a reply lost (dropped by fault injection) is never sent again;
- the motor's law ``tau = kp (p_des - p) + kd (v_des - v) + t_ff`` is computed from the
  *decoded*, quantised command and limited by the model's torque range (its current limit);
- reported positions wrap at the ends of the position range, as the firmware's do.

The plant behind the motors is anything with ``reset_state(q, qd)``, ``step(q_ref, qd_ref, kp,
kd, tau_ff)`` (one control period of the impedance law), ``read(q, qd, tau)``, ``close()`` and
``period``: the arm's ``drivers.sim.physics.PyBulletArm`` (which the command or the test that
starts the emulator builds: this module imports no physics), or ``RotorPlant`` (independent
rotors, for benchmarks with more motors than an arm has).

Two modes:

- ``lockstep``: the plant advances one period when every motor has received a command since the
  last advance; the replies to those commands carry the state after the step (the state the
  next tick reads, as the sim driver's lockstep gives it). Special frames are answered at once
  and do not advance time. Deterministic: nothing depends on the wall clock, the faults' RNG is
  seeded, and ``wait_handled`` lets an in-process driver know that every frame it sent has been
  dealt with (answered, or its answer deliberately lost), so a dropped reply is detected at once
  without a timeout.
- ``realtime``: the plant advances on the emulator's own clock, one period at a time; commands
  are answered at once with the present state and act from the next physics step.

Faults (``EmulatorFaults``, or the ``set_*`` methods at run time): drop, delay or corrupt a
fraction of replies (seeded RNG; a delayed reply is sent ``delay_us`` later in real time, one
tick later in lockstep), an AK error code from one motor after some ticks (the motor then stops
driving, as a faulted controller does), silent motors (they act, but never answer).

A reply delayed in lockstep reaches the driver during the next tick's collection, ahead of that
tick's own reply: like the real bus, with no sequence number in a reply, it cannot be told from
a fresh one, so the driver counts the tick it missed, and the newest reply wins.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import can
import numpy as np

from drivers.can.config import EmulatorFaults, MitCanConfig
from drivers.can.mapping import JointMapping
from drivers.can.mit import (
    COMMAND_LENGTH,
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    ZERO_POSITION,
    MotorRanges,
    is_special,
    pack_reply,
    resolve_model,
    unpack_command,
)

MODES = ("lockstep", "realtime")


class Plant(Protocol):
    """What the emulator drives: one control period of the motor law per ``step``."""

    period: float

    def reset_state(self, q: np.ndarray, qd: np.ndarray) -> None: ...

    def step(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None: ...

    def read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None: ...

    def close(self) -> None: ...


class RotorPlant:
    """Independent rotors of inertia ``inertia`` (kg m^2), one per motor, no gravity.

    The same impedance law as ``PyBulletArm`` at every substep (semi-implicit Euler), clamped to
    ``torque_limit``. For benchmarks of the bus path with more motors than the arm has.
    """

    def __init__(
        self,
        joints: int,
        period: float,
        *,
        inertia: float = 0.01,
        torque_limit: Sequence[float] | float = 18.0,
        substeps: int = 4,
    ) -> None:
        self.joints = joints
        self.period = float(period)
        self.substeps = int(substeps)
        self._dt = self.period / self.substeps
        self._inv_inertia = 1.0 / float(inertia)
        self._limit = np.broadcast_to(np.asarray(torque_limit, float), (joints,)).copy()
        self._q = np.zeros(joints)
        self._qd = np.zeros(joints)
        self._tau = np.zeros(joints)
        self._work = np.zeros(joints)

    def reset_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        self._q[:] = q
        self._qd[:] = qd
        self._tau[:] = 0.0

    def step(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        q, qd, tau, work = self._q, self._qd, self._tau, self._work
        for _ in range(self.substeps):
            np.subtract(q_ref, q, out=tau)
            np.multiply(tau, kp, out=tau)
            np.subtract(qd_ref, qd, out=work)
            np.multiply(work, kd, out=work)
            np.add(tau, work, out=tau)
            np.add(tau, tau_ff, out=tau)
            np.clip(tau, -self._limit, self._limit, out=tau)
            np.multiply(tau, self._inv_inertia * self._dt, out=work)
            np.add(qd, work, out=qd)
            np.multiply(qd, self._dt, out=work)
            np.add(q, work, out=q)

    def read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:] = self._q
        qd[:] = self._qd
        tau[:] = self._tau

    def close(self) -> None:
        pass


class ArmMember(Protocol):
    """One bus's emulator in front of a ``SharedArm`` in lockstep: told when the arm stepped."""

    def _stepped(self) -> None: ...


class SharedArm:
    """One plant (the arm, in joint terms) behind the motors of several buses, each motor geared
    to its joint (``drivers.can.mapping``: the driver's mapping the other way round).

    Each bus's ``MotorEmulator`` drives a ``BusView`` of it: the view turns its motors' law into
    the joints' (``p``, ``v``, ``kp``, ``kd``, ``t`` of the motor to ``q_ref``, ``qd_ref``,
    ``kp``, ``kd``, ``tau_ff`` of the joint, the motor's torque range times the gear as the
    plant's clamp) and the joints' state into its motors'. In lockstep the arm advances one
    period when every bus has given its motors' commands, then each bus answers with the state
    after the step (``submit``); in real time, when every bus's clock has ticked once.

    ``joints_of[b]`` is the slice of joints bus ``b`` drives (the driver's joint order: the
    buses' motors in turn). The plant is closed when every view is.

    ``park``: while no motor on any bus is in motor mode the arm holds still where it is, at
    rest (as joints with holding brakes do), instead of falling and, undamped, swinging for
    ever; ``malc emulate`` parks its real-time arm, which waits for runs for hours.
    """

    def __init__(
        self, plant: Plant, mapping: JointMapping, joints_of: Sequence[slice], *, mode: str,
        park: bool = False,
    ) -> None:
        self.plant = plant
        self.mapping = mapping
        self.mode = mode
        self.park = park
        self.parked = False
        self.period = float(plant.period)
        n = mapping.joints
        self._command = np.zeros((5, n))
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)
        plant.read(self._q, self._qd, self._tau)
        self._lock = threading.Lock()  # the plant and the buffers
        self._ready: set[int] = set()
        self._members: dict[int, ArmMember] = {}
        self.views = [BusView(self, b, s) for b, s in enumerate(joints_of)]
        self._open = len(self.views)
        self.ticks = 0

    @property
    def closed(self) -> bool:
        return self._open <= 0

    def _store(self, b: int, p: np.ndarray, v: np.ndarray, kp: np.ndarray, kd: np.ndarray,
               t: np.ndarray) -> None:
        with self._lock:
            self.mapping.to_joint_command(p, v, kp, kd, t, self._command, self.views[b].joints)
            if self.mode == "realtime":
                self._ready.add(b)
                if len(self._ready) == len(self.views):
                    self._step()

    def _step(self) -> None:
        self._ready.clear()
        if self.park and not any(view.driving for view in self.views):
            if not self.parked:
                self.parked = True
                self.plant.reset_state(self._q.copy(), np.zeros_like(self._qd))
                self.plant.read(self._q, self._qd, self._tau)
            self.ticks += 1
            return
        self.parked = False
        c = self._command
        self.plant.step(c[0], c[1], c[2], c[3], c[4])
        self.plant.read(self._q, self._qd, self._tau)
        self.ticks += 1

    def submit(self, b: int, emulator: ArmMember) -> None:
        """Lockstep: bus ``b``'s motors all have this tick's command; when every bus's have,
        the arm steps and every bus's emulator answers (outside this lock: the emulators' own
        locks are never taken while it is held)."""
        with self._lock:
            self._members[b] = emulator
            self._ready.add(b)
            if len(self._ready) < len(self.views):
                return
            self._step()
            members = [self._members[i] for i in sorted(self._members)]
        for member in members:
            member._stepped()

    def _read(self, b: int, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        with self._lock:
            self.mapping.to_motor_state(self._q, self._qd, self._tau, q, qd, tau,
                                        self.views[b].joints)

    def _reset(self, b: int, q_m: np.ndarray, qd_m: np.ndarray) -> None:
        with self._lock:
            s = self.views[b].joints
            self._q[s] = self.mapping.to_joint_position(q_m, s)
            self._qd[s] = qd_m * self.mapping.per_gear[s]
            self.plant.reset_state(self._q.copy(), self._qd.copy())
            self.plant.read(self._q, self._qd, self._tau)

    def _close(self) -> None:
        with self._lock:
            self._open -= 1
            if self._open == 0:
                self.plant.close()

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the arm's ``(q, qd, tau)`` in joint terms, as of the last step."""
        with self._lock:
            return self._q.copy(), self._qd.copy(), self._tau.copy()


class BusView:
    """The part of a ``SharedArm`` one bus's motors drive: a ``Plant`` in motor terms."""

    def __init__(self, arm: SharedArm, index: int, joints: slice) -> None:
        self.arm = arm
        self.index = index
        self.joints = joints
        self.period = arm.period
        self.driving = False  # a motor of this bus is in motor mode (its emulator says)

    def reset_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        self.arm._reset(self.index, np.asarray(q, float), np.asarray(qd, float))

    def step(self, q_ref: np.ndarray, qd_ref: np.ndarray, kp: np.ndarray, kd: np.ndarray,
             tau_ff: np.ndarray) -> None:
        self.arm._store(self.index, q_ref, qd_ref, kp, kd, tau_ff)

    def submit(self, emulator: ArmMember) -> None:
        self.arm.submit(self.index, emulator)

    def read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        self.arm._read(self.index, q, qd, tau)

    def close(self) -> None:
        self.arm._close()


@dataclass
class EmulatorStats:
    """What the emulator did, for tests and reports."""

    frames: int = 0  # frames addressed to our motors, any length
    ignored: int = 0  # of those, not 8 bytes long
    commands: int = 0  # command frames acted on (in motor mode)
    specials: int = 0
    replies: int = 0
    dropped: int = 0
    delayed: int = 0
    corrupted: int = 0
    silenced: int = 0  # replies not sent because the motor is silent
    ticks: int = 0  # plant periods advanced
    timeouts: int = 0  # command timeouts (real time)


class MotorEmulator:
    """All motors of one bus, with ``plant`` behind them. See the module docstring.

    Parameters
    ----------
    bus:
        An open python-can bus (the emulator shuts it down in ``stop``).
    motor_ids, models:
        Per joint: the motor's CAN id and its model name or ranges.
    plant:
        The physics (``Plant``); its joint order is ``motor_ids``' order. Closed by ``stop``.
    mode:
        ``"lockstep"`` or ``"realtime"``.
    host_id, reply_length:
        Identifier and length (6 or 8) of the replies.
    command_timeout_s:
        Real time: a motor in motor mode zeroes its command when none came for this long
        (0 = never).
    faults:
        Faults to inject from the start (``EmulatorFaults``).
    temperature_c:
        The temperature byte of 8-byte replies.
    """

    def __init__(
        self,
        bus: can.BusABC | None,
        motor_ids: Sequence[int],
        models: Sequence[str | MotorRanges],
        plant: Plant,
        *,
        mode: str = "lockstep",
        host_id: int = 0,
        reply_length: int = 8,
        command_timeout_s: float = 0.1,
        faults: EmulatorFaults | None = None,
        temperature_c: int = 30,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if reply_length not in (6, 8):
            raise ValueError(f"reply_length must be 6 or 8, got {reply_length}")
        if len(motor_ids) != len(models) or len(set(motor_ids)) != len(motor_ids):
            raise ValueError("one model per motor, and motor ids must be unique")
        self.bus = bus
        self._deliver: Callable[[can.Message], None] | None = None
        self.motor_ids = [int(m) for m in motor_ids]
        self.ranges = [resolve_model(m) for m in models]
        self.plant = plant
        self.mode = mode
        self.host_id = int(host_id)
        self.reply_length = int(reply_length)
        self.command_timeout_s = float(command_timeout_s)
        self.temperature_c = int(temperature_c)
        self.period = float(plant.period)
        n = len(self.motor_ids)
        self._index = {m: j for j, m in enumerate(self.motor_ids)}

        # Motor firmware state, per joint.
        self.motor_mode = [False] * n
        self._command = np.zeros((5, n))  # decoded p_des, v_des, kp, kd, t_ff (motor frame)
        self._last_command_s = [0.0] * n
        self._zero_offset = np.zeros(n)  # plant position that the motor reports as 0
        self._received = [0] * n  # lockstep: command frames since the last plant step
        self.last_frame: dict[int, bytes] = {}

        # Plant I/O buffers (allocated once).
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)
        self._q_ref = np.zeros(n)
        self._active = np.zeros((5, n))
        self._mask = np.zeros(n)

        # Faults.
        faults = faults or EmulatorFaults()
        self._rng = np.random.default_rng(faults.seed)
        self._drop = faults.drop
        self._delay = faults.delay
        self._delay_s = faults.delay_us * 1e-6
        self._corrupt = faults.corrupt
        self._silent: set[int] = set(faults.silent)
        self._error_code = [0] * n
        self._error_at: dict[int, tuple[int, int]] = {}
        self._held: list[can.Message] = []  # lockstep: delayed replies for the next tick
        self._timed: list[tuple[float, int, can.Message]] = []  # real time: (due, seq, msg)
        self._seq = 0
        unused = sorted(set(range(1, 256)) - {m & 0xFF for m in self.motor_ids})
        self._bogus_id = unused[0] if unused else 0

        self.stats = EmulatorStats()
        self._handled = 0
        # One bus's view of an arm whose motors are on several buses (SharedArm): in lockstep
        # the arm steps when every bus has its commands, then each bus answers.
        self._view = plant if isinstance(plant, BusView) else None
        self._submit = False
        self._cond = threading.Condition()
        if faults.error_motor:
            self.set_error(faults.error_motor, faults.error_code, after_ticks=faults.error_after)
        self._running = threading.Event()
        self._started = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.plant.read(self._q, self._qd, self._tau)

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> MotorEmulator:
        """Start answering: on a bus of its own, a daemon thread that reads it; in process
        (``connect``), the clock thread in real time and nothing in lockstep (``handle``
        answers each frame in the sender's thread)."""
        self._started = True
        if self._thread is None and (self.bus is not None or self.mode == "realtime"):
            self._running.set()
            where = self.bus.channel_info if self.bus is not None else "in process"
            self._thread = threading.Thread(
                target=self._run, name=f"mit-emulator-{where}", daemon=True
            )
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread, shut its bus down and close the plant. May be called twice."""
        self._started = False
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        try:
            if self.bus is not None:
                self.bus.shutdown()
        finally:
            self.plant.close()

    # -- in process (drivers.can.emulator.bus) -----------------------------------------------

    def connect(self, deliver: Callable[[can.Message], None]) -> None:
        """Serve in process: replies go to ``deliver`` instead of a bus (``bus`` is None)."""
        if self.bus is not None:
            raise ValueError("this emulator answers on a bus of its own")
        self._deliver = deliver

    def handle(self, msg: can.Message) -> None:
        """One frame from the host, dealt with before this returns (in process)."""
        self._on_frame(msg, time.monotonic())

    def __enter__(self) -> MotorEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        """Answering: started, not stopped, and its thread (if it needs one) running."""
        if self.bus is None and self.mode == "lockstep":
            return self._started and self.error is None
        return self._thread is not None and self._thread.is_alive()

    # -- fault controls (thread-safe) --------------------------------------------------------

    def set_silent(self, motor_id: int | None = None, silent: bool = True) -> None:
        """Make one motor (or all, ``motor_id=None``) stop answering, or answer again."""
        with self._cond:
            ids = self.motor_ids if motor_id is None else [motor_id]
            for m in ids:
                (self._silent.add if silent else self._silent.discard)(m)

    def set_error(self, motor_id: int, code: int, *, after_ticks: int = 0) -> None:
        """Report AK error ``code`` from ``motor_id`` once ``after_ticks`` more plant ticks pass."""
        with self._cond:
            j = self._index[motor_id]
            if after_ticks <= 0:
                self._error_code[j] = int(code)
            else:
                self._error_at[j] = (self.stats.ticks + after_ticks, int(code))

    def set_faults(
        self, *, drop: float | None = None, delay: float | None = None, corrupt: float | None = None
    ) -> None:
        """Change the fractions of dropped, delayed and corrupted replies."""
        with self._cond:
            if drop is not None:
                self._drop = drop
            if delay is not None:
                self._delay = delay
            if corrupt is not None:
                self._corrupt = corrupt

    def set_state(self, q: Sequence[float], qd: Sequence[float] | None = None) -> None:
        """Put the plant at joint positions ``q`` and velocities ``qd`` (default rest)."""
        with self._cond:
            rest = np.zeros(len(self.motor_ids)) if qd is None else np.asarray(qd, float)
            self.plant.reset_state(np.asarray(q, float), rest)
            self.plant.read(self._q, self._qd, self._tau)

    def in_motor_mode(self, motor_id: int) -> bool:
        return self.motor_mode[self._index[motor_id]]

    def command_of(self, motor_id: int) -> tuple[float, float, float, float, float]:
        """The decoded command a motor remembers: ``(p, v, kp, kd, t)``."""
        j = self._index[motor_id]
        return tuple(float(x) for x in self._command[:, j])  # type: ignore[return-value]

    def plant_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the plant's ``(q, qd, tau)`` as of the last step."""
        with self._cond:
            return self._q.copy(), self._qd.copy(), self._tau.copy()

    # -- in-process synchronisation ----------------------------------------------------------

    @property
    def handled(self) -> int:
        """Frames to our motors dealt with so far (answered, ignored or answer lost)."""
        return self._handled

    def wait_handled(self, count: int, timeout: float) -> bool:
        """Wait until ``handled >= count``; False on timeout or if the thread died.

        In lockstep every reply the emulator is going to send for those frames is on the bus
        when this returns True (python-can's virtual bus delivers inside ``send``).
        """
        end = time.monotonic() + timeout
        with self._cond:
            while self._handled < count:
                remaining = end - time.monotonic()
                if remaining <= 0 or not self.alive:
                    return self._handled >= count
                self._cond.wait(min(remaining, 0.1))
            return True

    # -- the thread --------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            if self.bus is None:
                self._run_clock()
            elif self.mode == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        except BaseException as exc:  # noqa: BLE001 - reported to the driver, not lost
            self.error = exc
            with self._cond:
                self._cond.notify_all()

    def _run_lockstep(self) -> None:
        assert self.bus is not None
        recv = self.bus.recv
        while self._running.is_set():
            msg = recv(timeout=0.05)
            if msg is not None:
                self._on_frame(msg, 0.0)

    def _run_clock(self) -> None:
        """In process, real time: the plant's clock and the delayed replies; frames come in
        through ``handle``."""
        period = self.period
        clock = time.monotonic
        next_step = clock() + period
        while self._running.is_set():
            now = clock()
            with self._cond:
                if now >= next_step:
                    self._advance()
                    self._check_timeouts(now)
                    next_step += period
                    if now - next_step > 10 * period:
                        next_step = now + period  # fell far behind (machine stalled): resync
                self._send_due(now)
                wait = next_step - now
                if self._timed:
                    wait = min(wait, self._timed[0][0] - now)
            if wait > 0:
                time.sleep(min(wait, period))

    def _run_realtime(self) -> None:
        assert self.bus is not None
        recv = self.bus.recv
        period = self.period
        clock = time.monotonic
        next_step = clock() + period
        while self._running.is_set():
            now = clock()
            if now >= next_step:
                with self._cond:
                    self._advance()
                    self._check_timeouts(now)
                next_step += period
                if now - next_step > 10 * period:
                    next_step = now + period  # fell far behind (machine stalled): resync
                # A motor behind on its physics still answers what came meanwhile: a step that
                # takes about a period on a loaded host would otherwise keep this loop stepping
                # and never reading the bus (a 20 kHz enable then found motors silent for 5 s).
                msg = recv(timeout=0.0)
                if msg is not None:
                    self._on_frame(msg, clock())
                continue
            self._send_due(now)
            wait = next_step - now
            if self._timed:
                wait = min(wait, self._timed[0][0] - now)
            msg = recv(timeout=max(wait, 0.0))
            if msg is not None:
                self._on_frame(msg, clock())

    # -- frames -----------------------------------------------------------------------------

    def _on_frame(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        j = self._index.get(msg.arbitration_id)
        if j is None:
            return  # other traffic (other hosts' replies, other buses' motors)
        with self._cond:
            try:
                self._on_motor_frame(j, bytes(msg.data), now)
            finally:
                self.stats.frames += 1
                self._handled += 1
                self._cond.notify_all()
        if self._submit:
            self._submit = False
            assert self._view is not None
            self._view.submit(self)

    def _on_motor_frame(self, j: int, data: bytes, now: float) -> None:
        if len(data) != COMMAND_LENGTH:
            self.stats.ignored += 1
            return
        self.last_frame[self.motor_ids[j]] = data
        if is_special(data):
            self.stats.specials += 1
            if data == ENTER_MOTOR_MODE:
                self.motor_mode[j] = True
                self._last_command_s[j] = now
            elif data == EXIT_MOTOR_MODE:
                self.motor_mode[j] = False
                self._command[:, j] = 0.0
            elif data == ZERO_POSITION:
                self._zero_offset[j] = self._q[j]
            self._reply(j)
            return
        if not self._error_code[j]:
            # Remembered in any mode, acted on only in motor mode: entering motor mode applies
            # the last command received (PROTOCOL.md's "the arm kicks" trap).
            self._command[:, j] = unpack_command(data, self.ranges[j])
            self._last_command_s[j] = now
            self.stats.commands += 1
        if self.mode == "realtime":
            self._reply(j)
            return
        self._received[j] += 1
        if all(self._received):
            if self._view is None:
                self._advance()
                self._reply_tick()
            else:
                # The arm steps when every bus's motors have their command (SharedArm.submit,
                # called by _on_frame once this emulator's lock is released).
                self._command_plant()
                self._submit = True

    def _reply_tick(self) -> None:
        """Lockstep, after the plant's step: the held replies, then one per command received."""
        for held in self._held:
            self._send(held)
        self._held.clear()
        for k, count in enumerate(self._received):
            for _ in range(count):
                self._reply(k)
            self._received[k] = 0

    def _stepped(self) -> None:
        """Lockstep on a shared arm: the arm stepped; read it and answer (SharedArm.submit)."""
        with self._cond:
            self._read_plant()
            self._reply_tick()
            self._cond.notify_all()

    def _advance(self) -> None:
        """One plant period with every motor's present command (zero outside motor mode)."""
        self._command_plant()
        self._read_plant()

    def _command_plant(self) -> None:
        active = self._active
        mask = self._mode_mask()
        if self._view is not None:
            self._view.driving = bool(mask.any())
        np.multiply(self._command, mask, out=active)
        np.add(active[0], self._zero_offset, out=self._q_ref)
        self.plant.step(self._q_ref, active[1], active[2], active[3], active[4])

    def _read_plant(self) -> None:
        self.plant.read(self._q, self._qd, self._tau)
        self.stats.ticks += 1
        for j, (tick, code) in list(self._error_at.items()):
            if self.stats.ticks >= tick:
                self._error_code[j] = code
                del self._error_at[j]
        for j, code in enumerate(self._error_code):
            if code:
                # A faulted controller stops driving its motor.
                self.motor_mode[j] = False
                self._command[:, j] = 0.0

    def _mode_mask(self) -> np.ndarray:
        mask = self._mask
        for j, mode in enumerate(self.motor_mode):
            mask[j] = 1.0 if mode else 0.0
        return mask

    def _check_timeouts(self, now: float) -> None:
        if self.command_timeout_s <= 0:
            return
        for j, mode in enumerate(self.motor_mode):
            if mode and now - self._last_command_s[j] > self.command_timeout_s:
                if np.any(self._command[:, j]):
                    self.stats.timeouts += 1
                self._command[:, j] = 0.0
                self._last_command_s[j] = now

    def _reply(self, j: int) -> None:
        motor_id = self.motor_ids[j]
        if motor_id in self._silent:
            self.stats.silenced += 1
            return
        r = self.ranges[j]
        # The firmware's position counter wraps at the range ends.
        p = (self._q[j] - self._zero_offset[j] - r.p_min) % r.position_span + r.p_min
        if self.reply_length == 8:
            data = pack_reply(
                motor_id,
                p,
                self._qd[j],
                self._tau[j],
                r,
                temperature=self.temperature_c,
                error=self._error_code[j],
            )
        else:
            data = pack_reply(motor_id, p, self._qd[j], self._tau[j], r)
        u = self._rng.random() if (self._drop or self._delay or self._corrupt) else 1.0
        if u < self._drop:
            self.stats.dropped += 1
            return
        if u < self._drop + self._corrupt:
            self.stats.corrupted += 1
            if self._rng.random() < 0.5:
                data = data[: int(self._rng.integers(1, 6))]  # a wrong length
            else:
                data = bytes((self._bogus_id,)) + data[1:]  # routed to no motor of ours
        msg = can.Message(arbitration_id=self.host_id, data=data, is_extended_id=False)
        if u >= self._drop + self._corrupt and u < self._drop + self._corrupt + self._delay:
            self.stats.delayed += 1
            if self.mode == "lockstep":
                self._held.append(msg)
            else:
                self._seq += 1
                heapq.heappush(self._timed, (time.monotonic() + self._delay_s, self._seq, msg))
            return
        self._send(msg)

    def _send_due(self, now: float) -> None:
        while self._timed and self._timed[0][0] <= now:
            self._send(heapq.heappop(self._timed)[2])

    def _send(self, msg: can.Message) -> None:
        if self._deliver is not None:
            self._deliver(msg)
        else:
            assert self.bus is not None
            self.bus.send(msg, timeout=0.1)
        self.stats.replies += 1


def bus_faults(settings: MitCanConfig, b: int) -> EmulatorFaults | None:
    """The faults bus ``b`` (from 0) injects: ``faults`` if its ``bus`` is 0 or ``b + 1``."""
    faults = settings.faults
    return faults if faults.bus in (0, b + 1) else None


def shared_arm(
    settings: MitCanConfig, plant: Plant, *, mode: str | None = None, park: bool = False
) -> SharedArm:
    """The arm behind every bus of ``settings``, with its joint mapping (``SharedArm``)."""
    joints_of, start = [], 0
    for bus in settings.bus_list():
        joints_of.append(slice(start, start + len(bus.motor_ids)))
        start += len(bus.motor_ids)
    mapping = JointMapping.of(settings, start)
    return SharedArm(plant, mapping, joints_of, mode=mode or settings.emulator_mode, park=park)


def plant_torque(settings: MitCanConfig) -> list[float]:
    """Each joint's clamp in the emulated arm: its motor's torque range through its gear
    (``t_max`` times ``gear_ratio``), not the controller's limits."""
    ranges = settings.motor_ranges()
    gears = list(settings.gear_ratio) or [1.0] * len(ranges)
    return [r.t_max * (gears[j] if j < len(gears) else 1.0) for j, r in enumerate(ranges)]


def serve_motors(
    settings: MitCanConfig, make_plant: Callable[[list[float]], Plant]
) -> MitCanConfig:
    """Serve every bus of ``settings`` in process (``drivers.can.emulator.bus``) with emulated
    motors, one arm behind all of them (``make_plant(plant_torque(settings))``, built afresh
    when the driver opens its buses again); the settings for the driver: the same, on
    interface ``malc-emulator``. Nothing runs until the driver opens a bus."""
    import dataclasses
    import functools

    from drivers.can.emulator.bus import serve

    torque = plant_torque(settings)
    lock = threading.Lock()
    current: list[SharedArm] = []
    opened: set[int] = set()

    def member(b: int) -> MotorEmulator:
        with lock:
            # A bus opened again (the driver reopened), or the arm closed: a fresh arm.
            if not current or current[0].closed or b in opened:
                current[:] = [shared_arm(settings, make_plant(torque))]
                opened.clear()
            opened.add(b)
            return bus_emulator_for(settings, current[0], b, None)

    for b, bus in enumerate(settings.bus_list()):
        serve(bus.channel, functools.partial(member, b))
    if not settings.buses:
        return dataclasses.replace(settings, interface="malc-emulator")
    return dataclasses.replace(settings, buses=[
        dataclasses.replace(bus, interface="malc-emulator") for bus in settings.buses])


def bus_emulator_for(
    settings: MitCanConfig,
    arm: SharedArm,
    b: int,
    bus: can.BusABC | None,
    *,
    mode: str | None = None,
) -> MotorEmulator:
    """The emulator of bus ``b`` (from 0) of ``settings``: its motors, in front of ``arm``."""
    config = settings.bus_list()[b]
    joints = arm.views[b].joints
    return MotorEmulator(
        bus,
        config.motor_ids,
        settings.motor_ranges()[joints],
        arm.views[b],
        mode=mode or settings.emulator_mode,
        host_id=settings.host_id,
        reply_length=settings.reply_length,
        command_timeout_s=settings.command_timeout_ms / 1000.0,
        faults=bus_faults(settings, b),
        temperature_c=settings.temperature_c,
    )


def emulator_for(
    settings: MitCanConfig, plant: Plant, bus: can.BusABC | None, *, mode: str | None = None
) -> MotorEmulator:
    """The emulator ``[driver.mit_can]`` describes, on ``bus`` (None: in process, for
    ``drivers.can.emulator.bus``), with ``plant`` behind the motors.

    The plant should clamp the motor law to each motor's torque range (its current limit), not
    to the arm's configured limits, which are the controller's business
    (``runtime.control.hardware.emulator_plant`` builds it so). The emulator closes the plant in
    ``stop()``, and here if it cannot be built.
    """
    try:
        return MotorEmulator(
            bus,
            settings.motor_ids,
            settings.motor_ranges(),
            plant,
            mode=mode or settings.emulator_mode,
            host_id=settings.host_id,
            reply_length=settings.reply_length,
            command_timeout_s=settings.command_timeout_ms / 1000.0,
            faults=settings.faults,
            temperature_c=settings.temperature_c,
        )
    except BaseException:
        plant.close()
        raise
