"""Foxglove: the arm's model for Foxglove's 3D panel, the live view, the shipped layout.

- ``runtime.arm.robot``: the arm's URDF as a trial file carries it (meshes embedded as
  ``data:`` URLs) and the link transforms (``foxglove.FrameTransforms``) for the joint angles.
- ``runtime.foxglove.live``: ``malc run --foxglove``: Foxglove's WebSocket server (the
  ``foxglove-sdk`` package) streaming a run's channels while it runs, off the loop's thread.
- ``runtime.foxglove.replay``: ``malc replay RUN --foxglove``: a logged run, again, at its pace.
- ``runtime.foxglove.layout``: ``malc foxglove-layout``: the layout JSON the Foxglove app imports.
- ``runtime.foxglove.client``: a minimal Foxglove WebSocket client (the bench's subscriber).
- ``runtime.bench.foxglove_view``: loop lateness with the live view off and on, a client connected.

The channels themselves (topics, schemas, message layout) are ``runtime.logs.channels`` and
``runtime.logs.messages``: the live view streams exactly what the trial files hold.
"""
