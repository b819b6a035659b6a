"""Robot-native input and output: robot logs (rosbag2, .mcap) in, ROS messages, TUM trajectories
and Rerun recordings out (docs/robot.md). Needs the ``robot`` extra (rosbags; rerun-sdk for .rrd).

- ``RobotLog(path, LogSpec(...))`` (``ride.robot.log``): a log as a route with the ``Sequence``
  interface; coarse poses from Odometry / PoseStamped / TF, ground truth optional.
- ``CameraModel``, ``make_rectifier`` (``ride.robot.camera``): CameraInfo and its undistortion.
- ``RosResultWriter``, ``TumTrajectoryWriter`` (``ride.robot.writer``); ``RerunWriter``,
  ``foxglove_layout`` (``ride.robot.viewers``).
- ``replay_log``, ``replay_main`` (``ride.robot.replay``): the runtime over a log, ``ride replay LOG``.
- ``is_robot_log`` (``ride.robot.detect``): whether a path is a log, importable without the extra.

Nothing is imported here, so that ``ride.robot.detect`` works where rosbags is not installed.
"""
