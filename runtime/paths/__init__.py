"""Desired paths: the paper's curve, ruckig waypoints and moves, Cartesian tool paths, recordings.

``desired_path(config)`` is the configured task's path, whichever kind it is.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from runtime.config import RunConfig
    from runtime.trial import DesiredPath


def desired_path(config: RunConfig) -> DesiredPath:
    """The task's desired path ``xD`` sampled at the loop rate."""
    task = config.task
    if task.kind == "paper":
        from runtime.paths.tasks import paper_path

        return paper_path(task.duration, config.loop.rate_hz, config.joints)
    if task.kind == "cartesian":
        from runtime.paths.cartesian import cartesian_path

        return cartesian_path(config)
    if task.kind == "recorded":
        from runtime.paths.recorded import recorded_path

        return recorded_path(config)
    from runtime.paths.motion import waypoint_path

    wp = task.waypoints
    return waypoint_path(
        np.asarray(wp.points, float),
        np.asarray(wp.velocity, float),
        np.asarray(wp.acceleration, float),
        np.asarray(wp.jerk, float),
        config.loop.rate_hz,
        pass_through=wp.pass_through,
    )
