"""ROS 2 sees the arm: rmw_zenoh's wire formats, a live publisher, and runs as rosbag2 bags.

- ``runtime.ros2.rmw``: rmw_zenoh's key expressions, liveliness tokens, QoS strings, GIDs and
  sample attachments, written from its source (runtime/status/CELL.md says which).
- ``runtime.ros2.messages``: the ROS 2 messages malc sends (``sensor_msgs/msg/JointState``,
  ``diagnostic_msgs/msg/DiagnosticArray``, ``tf2_msgs/msg/TFMessage``, ``std_msgs/msg/String``),
  built from a Record's rows or a trial file's messages and CDR-encoded by rosbags.
- ``runtime.ros2.publisher``: ``[ros2]``: /joint_states and /diagnostics on the status session,
  from a thread of its own, as an rmw_zenoh node would publish them.
- ``runtime.ros2.export``: ``malc export --ros2 RUN DIR``.
- ``runtime.bench.ros2_path``: ``malc bench``'s ``cell`` section: the loop's lateness with a router
  link and the ROS 2 publisher on and off.
"""
