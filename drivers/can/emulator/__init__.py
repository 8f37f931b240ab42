"""The MIT motor emulator: the motors' firmware twin (``motors``) and its python-can
interface ``malc-emulator`` (``bus``).

The public names are those of ``drivers.can.emulator.motors``.
"""

from drivers.can.emulator.motors import MODES as MODES
from drivers.can.emulator.motors import ArmMember as ArmMember  # noqa: F401
from drivers.can.emulator.motors import BusView as BusView
from drivers.can.emulator.motors import EmulatorStats as EmulatorStats
from drivers.can.emulator.motors import MotorEmulator as MotorEmulator
from drivers.can.emulator.motors import Plant as Plant
from drivers.can.emulator.motors import RotorPlant as RotorPlant
from drivers.can.emulator.motors import SharedArm as SharedArm
from drivers.can.emulator.motors import bus_emulator_for as bus_emulator_for
from drivers.can.emulator.motors import bus_faults as bus_faults
from drivers.can.emulator.motors import emulator_for as emulator_for
from drivers.can.emulator.motors import plant_torque as plant_torque
from drivers.can.emulator.motors import serve_motors as serve_motors
from drivers.can.emulator.motors import shared_arm as shared_arm
