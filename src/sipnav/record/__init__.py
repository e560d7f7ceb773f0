"""Recorded sessions (MCAP with Foxglove schemas, or ROS 2 messages in a rosbag2 bag) and their replay.

The ROS 2 profile's topic tables live in :mod:`sipnav.record.ros2_mcap` (imported on use: it needs rosbags).
"""

from .mcap_io import (
    PROFILES,
    TOPICS,
    McapRecorder,
    Recording,
    RecordingError,
    read_recording,
    recording,
)

__all__ = ["PROFILES", "TOPICS", "McapRecorder", "Recording", "RecordingError", "read_recording", "recording"]
