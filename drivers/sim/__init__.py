"""The ``sim`` driver: the paper's two-link arm (or any URDF arm) simulated in PyBullet."""
