"""The MIT motor protocol codec (bgkatz/motorcontrol, CubeMars/T-Motor AK "MIT mode").

Usable on its own, e.g. to decode a capture::

    >>> from drivers.can.mit import pack_command, unpack_reply
    >>> pack_command(0.0, 0.0, 0.0, 0.0, 0.0, "AK80-9").hex()
    '7fff7ff0000007ff'

Every field is an unsigned integer spread linearly over a range ``[lo, hi]`` (16 bits for
position, 12 for velocity, kp, kd and torque). The firmware truncates and does not clamp, so
values are clamped to the model's range before packing. Floats are SI units: rad, rad/s,
N m/rad, N m s/rad, N m.

Frames (PROTOCOL.md):

- command, host -> motor, id = motor id, 8 bytes: ``p(16) v(12) kp(12) kd(12) t(12)``;
- reply, motor -> host, id = host id, 6 bytes ``id p(16) v(12) t(12)``, 8 on AK motors with
  temperature (deg C) and an error code;
- special frames ``FF x7`` then ``FC`` (enter motor mode), ``FD`` (exit), ``FE`` (zero position).

Special-frame guard: a command saturated (or nearly) in p, v, kp, kd and the top of t packs to
``FF FF FF FF FF FF FF xx``, which the firmware would take for a special frame. ``pack_command``
never emits that: it lowers the position by one count (``0xFFFF -> 0xFFFE``, 0.38 mrad for the
standard +-12.5 rad range). Position is the field nudged because it is already saturated at its
range end there (the command asks for more than the motor can express), and one position count
is the smallest physical change of any field.

``CommandPacker`` and ``ReplyUnpacker`` are the allocation-light versions for a driver's
per-tick path: ranges are pre-resolved into scale factors and frames are written into
preallocated ``bytearray`` buffers.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

POSITION_BITS = 16
FIELD_BITS = 12
_P_MAX_COUNT = (1 << POSITION_BITS) - 1
_F_MAX_COUNT = (1 << FIELD_BITS) - 1

ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
ZERO_POSITION = bytes([0xFF] * 7 + [0xFE])
SPECIAL_FRAMES = frozenset({ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, ZERO_POSITION})

COMMAND_LENGTH = 8
REPLY_LENGTHS = (6, 8)


class MotorError(enum.IntEnum):
    """AK error codes, reply byte 7."""

    NONE = 0
    OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER = 5
    PHASE_CURRENT_UNBALANCE = 6

    @property
    def reason(self) -> str:
        """The user's words for the code: ``over-current``."""
        return self.name.lower().replace("_", "-")


def error_reason(code: int) -> str:
    """Reason text for an error code, also for codes outside the table."""
    try:
        return MotorError(code).reason
    except ValueError:
        return f"unknown error code {code}"


@dataclass(frozen=True)
class MotorRanges:
    """The ranges a motor model spreads each field over (SI units).

    Position and velocity and torque are symmetric in every known firmware, kp and kd start at 0;
    the general ``[lo, hi]`` form is kept so a config can override any of them.
    """

    p_min: float = -12.5
    p_max: float = 12.5
    v_min: float = -50.0
    v_max: float = 50.0
    kp_min: float = 0.0
    kp_max: float = 500.0
    kd_min: float = 0.0
    kd_max: float = 5.0
    t_min: float = -18.0
    t_max: float = 18.0

    def __post_init__(self) -> None:
        for name in ("p", "v", "kp", "kd", "t"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not lo < hi:
                raise ValueError(f"{name} range must have min < max, got [{lo}, {hi}]")

    @property
    def position_span(self) -> float:
        """Width of the position range, rad: reported positions wrap by this much."""
        return self.p_max - self.p_min

    def torque_step(self) -> float:
        """Torque of one count, N m (the resolution of feedforward and reported torque)."""
        return (self.t_max - self.t_min) / _F_MAX_COUNT

    def position_step(self) -> float:
        """Position of one count, rad."""
        return (self.p_max - self.p_min) / _P_MAX_COUNT

    def velocity_step(self) -> float:
        """Velocity of one count, rad/s: what a reply's 12-bit velocity field resolves (0.0244
        rad/s on the +-50 rad/s models). The firmware truncates, so a true speed reads as the
        count below it: -half a count up to one and a half counts read as the two counts
        either side of zero."""
        return (self.v_max - self.v_min) / _F_MAX_COUNT


def _model(v: float, t: float) -> MotorRanges:
    return MotorRanges(v_min=-v, v_max=v, t_min=-t, t_max=t)


# CubeMars AK manual (PROTOCOL.md's table): position +-12.5 rad, kp 0..500, kd 0..5 for all.
MOTOR_MODELS: dict[str, MotorRanges] = {
    "AK10-9": _model(50.0, 65.0),
    "AK60-6": _model(45.0, 15.0),
    "AK70-10": _model(50.0, 25.0),
    "AK80-6": _model(76.0, 12.0),
    "AK80-9": _model(50.0, 18.0),
    "AK80-64": _model(8.0, 144.0),
}


def resolve_model(model: str | MotorRanges) -> MotorRanges:
    """The ranges of a model name or ranges object; an unknown name is a ``KeyError``."""
    if isinstance(model, MotorRanges):
        return model
    try:
        return MOTOR_MODELS[model]
    except KeyError:
        raise KeyError(
            f"unknown motor model {model!r} (known: {', '.join(MOTOR_MODELS)})"
        ) from None


def to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """The firmware's ``float_to_uint``: truncates; ``x`` is clamped to ``[lo, hi]`` first.

    NaN raises ``ValueError``: there is no count that would stand for it safely.
    """
    x = lo if x < lo else hi if x > hi else x
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """The firmware's ``uint_to_float``."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def _command_bytes(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    if p == _P_MAX_COUNT and v == kp == kd == _F_MAX_COUNT and t >> 8 == 0xF:
        p -= 1  # the special-frame guard (module docstring)
    return bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            (v & 0xF) << 4 | kp >> 8,
            kp & 0xFF,
            kd >> 4,
            (kd & 0xF) << 4 | t >> 8,
            t & 0xFF,
        )
    )


def pack_command(
    p: float, v: float, kp: float, kd: float, t: float, model: str | MotorRanges
) -> bytes:
    """The 8 data bytes of a command frame; each value is clamped to the model's range."""
    r = resolve_model(model)
    return _command_bytes(
        to_uint(p, r.p_min, r.p_max, POSITION_BITS),
        to_uint(v, r.v_min, r.v_max, FIELD_BITS),
        to_uint(kp, r.kp_min, r.kp_max, FIELD_BITS),
        to_uint(kd, r.kd_min, r.kd_max, FIELD_BITS),
        to_uint(t, r.t_min, r.t_max, FIELD_BITS),
    )


def unpack_command(
    data: bytes | bytearray, model: str | MotorRanges
) -> tuple[float, float, float, float, float]:
    """``(p, v, kp, kd, t)`` of a command frame's 8 data bytes (the firmware's decoding)."""
    if len(data) != COMMAND_LENGTH:
        raise ValueError(f"a command frame has 8 data bytes, got {len(data)}")
    r = resolve_model(model)
    p = data[0] << 8 | data[1]
    v = data[2] << 4 | data[3] >> 4
    kp = (data[3] & 0xF) << 8 | data[4]
    kd = data[5] << 4 | data[6] >> 4
    t = (data[6] & 0xF) << 8 | data[7]
    return (
        to_float(p, r.p_min, r.p_max, POSITION_BITS),
        to_float(v, r.v_min, r.v_max, FIELD_BITS),
        to_float(kp, r.kp_min, r.kp_max, FIELD_BITS),
        to_float(kd, r.kd_min, r.kd_max, FIELD_BITS),
        to_float(t, r.t_min, r.t_max, FIELD_BITS),
    )


def pack_reply(
    motor_id: int,
    p: float,
    v: float,
    t: float,
    model: str | MotorRanges,
    *,
    temperature: int | None = None,
    error: int | None = None,
) -> bytes:
    """A reply's data: 6 bytes, or 8 (AK) when ``temperature`` or ``error`` is given.

    Values are clamped to the range; a firmware wraps position instead (the emulator wraps it
    before calling this). ``motor_id`` is the low byte of the motor's id.
    """
    r = resolve_model(model)
    pu = to_uint(p, r.p_min, r.p_max, POSITION_BITS)
    vu = to_uint(v, r.v_min, r.v_max, FIELD_BITS)
    tu = to_uint(t, r.t_min, r.t_max, FIELD_BITS)
    body = (motor_id & 0xFF, pu >> 8, pu & 0xFF, vu >> 4, (vu & 0xF) << 4 | tu >> 8, tu & 0xFF)
    if temperature is None and error is None:
        return bytes(body)
    temp = 0 if temperature is None else max(0, min(255, int(temperature)))
    return bytes((*body, temp, 0 if error is None else int(error) & 0xFF))


def unpack_reply(
    data: bytes | bytearray, model: str | MotorRanges
) -> tuple[int, float, float, float]:
    """``(motor_id, p, v, t)`` of a reply's 6 or 8 data bytes."""
    if len(data) not in REPLY_LENGTHS:
        raise ValueError(f"a reply has 6 or 8 data bytes, got {len(data)}")
    r = resolve_model(model)
    p = data[1] << 8 | data[2]
    v = data[3] << 4 | data[4] >> 4
    t = (data[4] & 0xF) << 8 | data[5]
    return (
        data[0],
        to_float(p, r.p_min, r.p_max, POSITION_BITS),
        to_float(v, r.v_min, r.v_max, FIELD_BITS),
        to_float(t, r.t_min, r.t_max, FIELD_BITS),
    )


def reply_status(data: bytes | bytearray) -> tuple[int, int] | None:
    """``(temperature deg C, error code)`` of an 8-byte AK reply, None for a 6-byte one."""
    if len(data) == 8:
        return data[6], data[7]
    return None


def is_special(data: bytes | bytearray) -> bool:
    """True for the frames a motor takes as enter/exit motor mode or zero position."""
    return len(data) == COMMAND_LENGTH and all(b == 0xFF for b in data[:7])


class _Scale:
    """One field's range, pre-resolved. The arithmetic is the same expression, in the same
    order, as ``to_uint``/``to_float`` so both give identical counts and floats to the last bit
    (a precomputed reciprocal would differ by one count at exact range ends)."""

    __slots__ = ("lo", "hi", "span", "counts")

    def __init__(self, lo: float, hi: float, bits: int) -> None:
        self.lo, self.hi = lo, hi
        self.span = hi - lo
        self.counts = (1 << bits) - 1


class CommandPacker:
    """Packs one tick's commands for n motors into preallocated 8-byte buffers.

    ``frames[j]`` is rewritten in place by ``pack``; the bytes equal ``pack_command``'s. The
    per-joint work is plain Python on floats, unrolled: for the handful of motors one CAN bus
    carries it is cheaper than numpy's per-call overhead (about 2.5 us for two motors here;
    tests/drivers/can/test_can_codec.py measures it).
    """

    def __init__(self, models: Sequence[str | MotorRanges]) -> None:
        ranges = [resolve_model(m) for m in models]
        # Per joint and field: (lo, hi, counts, span), the terms of to_uint in its own order.
        self._scales = [
            (
                (r.p_min, r.p_max, _P_MAX_COUNT, r.p_max - r.p_min),
                (r.v_min, r.v_max, _F_MAX_COUNT, r.v_max - r.v_min),
                (r.kp_min, r.kp_max, _F_MAX_COUNT, r.kp_max - r.kp_min),
                (r.kd_min, r.kd_max, _F_MAX_COUNT, r.kd_max - r.kd_min),
                (r.t_min, r.t_max, _F_MAX_COUNT, r.t_max - r.t_min),
            )
            for r in ranges
        ]
        self.frames = [bytearray(COMMAND_LENGTH) for _ in ranges]

    def pack(
        self,
        q_ref: Sequence[float] | np.ndarray,
        qd_ref: Sequence[float] | np.ndarray,
        kp: Sequence[float] | np.ndarray,
        kd: Sequence[float] | np.ndarray,
        tau_ff: Sequence[float] | np.ndarray,
    ) -> list[bytearray]:
        """Fill ``frames`` from per-joint arrays (clamped to each model's ranges).

        NaN raises ``ValueError`` (as ``to_uint``): comparisons with NaN are false, so it
        passes the clamp and ``int()`` refuses it; no count would stand for it safely.
        """
        qs, vs, kps, kds = _floats(q_ref), _floats(qd_ref), _floats(kp), _floats(kd)
        ts = _floats(tau_ff)
        frames = self.frames
        for j, (sp, sv, skp, skd, st) in enumerate(self._scales):
            x = qs[j]
            lo, hi, n, span = sp
            p = int(((lo if x < lo else hi if x > hi else x) - lo) * n / span)
            x = vs[j]
            lo, hi, n, span = sv
            v = int(((lo if x < lo else hi if x > hi else x) - lo) * n / span)
            x = kps[j]
            lo, hi, n, span = skp
            kpu = int(((lo if x < lo else hi if x > hi else x) - lo) * n / span)
            x = kds[j]
            lo, hi, n, span = skd
            kdu = int(((lo if x < lo else hi if x > hi else x) - lo) * n / span)
            x = ts[j]
            lo, hi, n, span = st
            t = int(((lo if x < lo else hi if x > hi else x) - lo) * n / span)
            if p == _P_MAX_COUNT and v == kpu == kdu == _F_MAX_COUNT and t >> 8 == 0xF:
                p -= 1  # the special-frame guard (module docstring)
            frames[j][:] = (
                p >> 8,
                p & 0xFF,
                v >> 4,
                (v & 0xF) << 4 | kpu >> 8,
                kpu & 0xFF,
                kdu >> 4,
                (kdu & 0xF) << 4 | t >> 8,
                t & 0xFF,
            )
        return frames


def _floats(x: Sequence[float] | np.ndarray) -> list[float]:
    # One C call for a numpy array instead of a numpy scalar per element.
    return x.tolist() if isinstance(x, np.ndarray) else [float(v) for v in x]


class ReplyUnpacker:
    """Decodes replies for the motors of one bus without allocating beyond Python floats.

    ``index[motor_id & 0xFF]`` is the joint a reply belongs to (replies are routed by byte 0).
    """

    def __init__(self, motor_ids: Sequence[int], models: Sequence[str | MotorRanges]) -> None:
        ranges = [resolve_model(m) for m in models]
        self.index: dict[int, int] = {int(m) & 0xFF: j for j, m in enumerate(motor_ids)}
        if len(self.index) != len(motor_ids):
            raise ValueError("motor ids must differ in their low byte (replies carry only it)")
        self._scales = [
            (
                _Scale(r.p_min, r.p_max, POSITION_BITS),
                _Scale(r.v_min, r.v_max, FIELD_BITS),
                _Scale(r.t_min, r.t_max, FIELD_BITS),
            )
            for r in ranges
        ]

    def unpack(self, data: bytes | bytearray) -> tuple[int, float, float, float] | None:
        """``(joint, p, v, t)`` of a reply, or None if it is malformed or not one of ours."""
        if len(data) not in REPLY_LENGTHS:
            return None
        j = self.index.get(data[0])
        if j is None:
            return None
        sp, sv, st = self._scales[j]
        p = data[1] << 8 | data[2]
        v = data[3] << 4 | data[4] >> 4
        t = (data[4] & 0xF) << 8 | data[5]
        return (
            j,
            p * sp.span / sp.counts + sp.lo,
            v * sv.span / sv.counts + sv.lo,
            t * st.span / st.counts + st.lo,
        )
