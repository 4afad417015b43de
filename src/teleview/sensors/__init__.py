"""Sensor data types and the pull interface. Adapters (kitti, mcap) live in their own modules; the core imports none."""

from .latest import LatestFrames
from .source import Sample, Source
from .types import Frame, Scan, SensorDataError, StreamInfo

__all__ = ["Frame", "LatestFrames", "Scan", "Sample", "SensorDataError", "Source", "StreamInfo"]
