"""Data types and sample data: :class:`RegistrationPair` and the bundled real LiDAR pair."""

from .pair import RegistrationPair
from .samples import SAMPLES, load_lidar_pair, sample_path

__all__ = ["RegistrationPair", "SAMPLES", "load_lidar_pair", "sample_path"]
