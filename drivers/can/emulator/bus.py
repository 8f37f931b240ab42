"""The motor emulator as a python-can bus: interface ``malc-emulator``.

Whoever starts an in-process emulator (``malc run`` for ``emulator = true``, a test, a user's own
script) says which emulator answers on a channel::

    from drivers.can.emulator.bus import serve
    serve("arm1", lambda: MotorEmulator(None, [1, 2], ["AK10-9", "AK80-9"], plant))
    bus = can.Bus(interface="malc-emulator", channel="arm1")

python-can finds the interface through the ``can.interface`` entry point that malc's package
declares. Each bus opened on the channel builds its own emulator from the factory, starts it and
stops it at ``shutdown()``; it is the host's end of a bus whose other end is the motors.

Synchronous: ``send`` hands the frame to the emulator at once, which answers (or deliberately
does not: dropped, delayed, silent, faulted) before ``send`` returns. In lockstep the replies
to a tick's commands are therefore queued when the last command has been sent, so a driver does
on this bus exactly what it does on hardware (send every command, collect until all answered
or the deadline) and a lost reply is lost deterministically. In real time the emulator's own
clock thread advances the plant and sends the delayed replies.

Everything the host sends and the emulator answers is also put on python-can's ``virtual`` bus
of the same channel name, and frames other nodes send there reach the host: a test taps or
injects traffic there as on a real bus.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import can


class BusEmulator(Protocol):
    """What answers on a served channel: the MIT motors (``drivers.can.emulator.motors``) or the CiA
    402 drives (``drivers.can.cia402.drive``) of one bus."""

    error: BaseException | None

    def connect(self, deliver: Callable[[can.Message], None]) -> None: ...

    def start(self) -> object: ...

    def handle(self, msg: can.Message) -> None: ...

    def stop(self) -> None: ...


_SERVED: dict[str, Callable[[], BusEmulator]] = {}
_LOCK = threading.Lock()


def serve(channel: str, make: Callable[[], BusEmulator]) -> None:
    """Answer buses opened on ``channel`` with the emulator ``make()`` builds (one per bus)."""
    with _LOCK:
        _SERVED[channel] = make


def served(channel: str) -> bool:
    """Whether an emulator answers on ``channel``."""
    with _LOCK:
        return channel in _SERVED


class EmulatorBus(can.BusABC):
    """The host's end of a bus whose other end is a ``BusEmulator`` (module docstring)."""

    def __init__(self, channel: Any = None, **kwargs: Any) -> None:
        name = str(channel)
        with _LOCK:
            make = _SERVED.get(name)
        if make is None:
            raise can.CanInitializationError(
                f"no motor emulator serves channel {name!r} (drivers.can.emulator.bus.serve)"
            )
        self.channel_info = f"malc motor emulator on {name!r}"
        self._queue: deque[can.Message] = deque()
        self._ready = threading.Condition()
        self._mirror = can.Bus(interface="virtual", channel=name)
        try:
            self.emulator: BusEmulator = make()
            self.emulator.connect(self._deliver)
            self.emulator.start()
        except BaseException:
            self._mirror.shutdown()
            raise
        super().__init__(channel=name, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.emulator.error is not None:
            raise can.CanOperationError(f"the motor emulator failed: {self.emulator.error!r}")
        self._mirror.send(msg, timeout=timeout)
        self.emulator.handle(msg)

    def _deliver(self, msg: can.Message) -> None:
        """A frame from the motors (called by the emulator, also from its clock thread)."""
        msg.timestamp = time.time()
        with self._ready:
            self._queue.append(msg)
            self._ready.notify()
        self._mirror.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._ready:
                if self._queue:
                    return self._queue.popleft(), False
            other = self._mirror.recv(timeout=0.0)
            if other is not None:
                return other, False
            remaining = None if end is None else end - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None, False
            with self._ready:
                if not self._queue:
                    # Short waits: frames from other nodes arrive on the mirror, not here.
                    self._ready.wait(0.001 if remaining is None else min(remaining, 0.001))

    def shutdown(self) -> None:
        try:
            self.emulator.stop()
        finally:
            self._mirror.shutdown()
            super().shutdown()
