"""The MIT motor emulator: the motors' firmware twin (``motors``) and its python-can
interface ``malc-emulator`` (``bus``).

The public names are those of ``drivers.can.emulator.motors``.
"""

from drivers.can.emulator.motors import (  # noqa: F401
    BusView as BusView,
    EmulatorStats as EmulatorStats,
    MODES as MODES,
    MotorEmulator as MotorEmulator,
    Plant as Plant,
    RotorPlant as RotorPlant,
    SharedArm as SharedArm,
    bus_emulator_for as bus_emulator_for,
    bus_faults as bus_faults,
    emulator_for as emulator_for,
    shared_arm as shared_arm,
)
