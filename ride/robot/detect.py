"""Whether a path is a robot log, without importing rosbags (for the ``ride replay`` dispatch)."""

from __future__ import annotations

from pathlib import Path


def is_robot_log(path: str | Path) -> bool:
    """``.mcap`` or ROS 1 ``.bag`` file, or a rosbag2 folder (it has ``metadata.yaml``); a TUM
    sequence folder (``rgb.txt``, ``groundtruth.txt``) is not."""
    p = Path(path)
    return (p.is_file() and p.suffix in (".mcap", ".bag")) or (p.is_dir() and (p / "metadata.yaml").is_file())
