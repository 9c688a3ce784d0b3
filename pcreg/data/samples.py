"""Sample data shipped inside the package (see the LICENSE file beside each sample)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from ..validation import check_option
from .pair import RegistrationPair

__all__ = ["SAMPLES", "sample_path", "load_lidar_pair"]

SAMPLES = {
    "lidar_pair": "two consecutive frames of a real spinning LiDAR (small_gicp 1.0.1 sample data, MIT), "
    "69,792 and 69,088 points in metres, with intensity and the ground-truth pose",
}
"""Names of the bundled samples and what they are."""


def sample_path(sample: str, filename: str) -> Path:
    """Path of a file of a bundled sample, e.g. ``sample_path("lidar_pair", "source.ply")``.

    Raises:
        ValueError: unknown sample.
        FileNotFoundError: no such file in the sample.
    """
    check_option(sample, "sample", SAMPLES)
    path = Path(str(resources.files("pcreg.data").joinpath("samples", sample, filename)))
    if not path.is_file():
        raise FileNotFoundError(f"sample {sample!r} has no file {filename!r}")
    return path


def load_lidar_pair() -> RegistrationPair:
    """Load the bundled real LiDAR pair with its ground-truth pose.

    Returns:
        A :class:`RegistrationPair` with ``extras["source_intensity"]`` and ``extras["target_intensity"]``.

    Shape:
        source: (69792, 3). target: (69088, 3). T_target_source: (4, 4).

    Example:
        >>> from pcreg.data import load_lidar_pair
        >>> pair = load_lidar_pair()
        >>> pair.source.shape, pair.target.shape
        ((69792, 3), (69088, 3))
    """
    import numpy as np

    from ..io import read_ply, read_transform

    clouds, extras = {}, {}
    for role in ("source", "target"):
        fields = read_ply(sample_path("lidar_pair", f"{role}.ply"))
        clouds[role] = np.stack([fields["x"], fields["y"], fields["z"]], axis=1).astype(np.float64)
        extras[f"{role}_intensity"] = fields["scalar_intensity"].astype(np.float64)
    T = read_transform(sample_path("lidar_pair", "T_target_source.txt"))
    return RegistrationPair(clouds["source"], clouds["target"], T, name="lidar_pair", extras=extras)
