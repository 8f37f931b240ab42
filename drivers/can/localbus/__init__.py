"""CAN buses between processes on one host: the python-can interface ``malc-local``.

``can.Bus(interface="malc-local", channel="arm0")`` in any number of processes of one user
joins them on one bus (``bus.LocalBus``); ``malc emulate`` serves a config's motors there.
LOCAL_BUS.md has the design, the wire format and the limits.
"""

from drivers.can.localbus.bus import DEFAULT_CHANNEL as DEFAULT_CHANNEL
from drivers.can.localbus.bus import INTERFACE as INTERFACE
from drivers.can.localbus.bus import LocalBus as LocalBus
from drivers.can.localbus.folder import runtime_folder as runtime_folder
