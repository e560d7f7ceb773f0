"""Recorded sessions (MCAP with Foxglove schemas) and their replay."""

from .mcap_io import (
    TOPICS,
    McapRecorder,
    Recording,
    RecordingError,
    read_recording,
    recording,
)

__all__ = ["TOPICS", "McapRecorder", "Recording", "RecordingError", "read_recording", "recording"]
