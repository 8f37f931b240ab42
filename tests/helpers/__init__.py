"""What the tests share: running malc, emulated CAN buses, log records, zenoh sessions, the
fault probe. Test modules import from here, never from each other."""
