"""The ``cia402-can`` driver: CiA 402 servo drives over CANopen in cyclic synchronous torque.

``objects`` (the objects, the state machine, malc's PDOs and the bus budget), ``config`` (the
``[driver.cia402_can]`` section), ``dictionary`` (a drive's EDS or DCF through canopen's parser),
``driver`` (the driver), ``drive`` (the emulated drive on canopen's ``LocalNode``) and
``generic-cst.eds`` (the emulated drive's EDS). PROTOCOL.md says what goes on the bus.
"""
