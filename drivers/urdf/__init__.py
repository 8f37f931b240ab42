"""URDF files as configs name them, and loading them into PyBullet (shared by the sim driver
and the runtime's URDF model; part of the driver contract, imports nothing of the runtime)."""
