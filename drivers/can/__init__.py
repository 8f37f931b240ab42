"""The ``mit-can`` driver, the MIT motor protocol codec and the motor emulator."""
