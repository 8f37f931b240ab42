"""Real-time control: the checks before anything moves, the driver's build, the loop, safety
and the sequencer of trials (reset, settle, trial, stop)."""
