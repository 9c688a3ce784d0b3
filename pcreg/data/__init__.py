"""Data types, sample data, pair generators, benchmark readers, augmentations and batching.

- :class:`RegistrationPair`: the (source, target, ground truth) type every dataset yields.
- :func:`load_lidar_pair`: the bundled real LiDAR pair.
- :class:`PairFiles`: your own pairs, from a folder of ``.npz`` files or a CSV manifest of cloud and pose files.
- Generators: :class:`ScanPairs` (partial-view pairs cut from any real scan; :func:`overlap_ratio`) and
  :class:`SyntheticScenes` (indoor-like scenes seen by two virtual depth cameras).
- Benchmark readers for their published layouts: :class:`ThreeDMatchPairs` (3DMatch / 3DLoMatch),
  :class:`KITTIPairs` (KITTI odometry), :class:`ETHPairs`; metadata pickles are read only with the
  data-only :func:`load_pickle` / :func:`load_pth`.
- Joint augmentations that keep ``T_target_source`` right (:class:`RandomRotation`, :class:`RandomCrop`,
  ..., :class:`AugmentedPairs`) and the packed batch :func:`collate_pairs`.

Everything except the pair type and the samples loads lazily (the generators need numba, batching needs torch).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from .pair import RegistrationPair
from .samples import SAMPLES, load_lidar_pair, sample_path

if TYPE_CHECKING:
    from ._unpickle import load_pickle, load_pth
    from .augment import (
        AUGMENTATION_PRESETS,
        AugmentedPairs,
        Compose,
        GaussianNoise,
        RandomCrop,
        RandomRotation,
        RandomScale,
        RandomSubsample,
        RandomTransform,
        UniformNoise,
        euler_to_rotation,
    )
    from .collate import PairBatch, collate_pairs
    from .eth import ETH_SCENES, ETHPairs
    from .kitti import (
        KITTI_EXCLUDED_PAIRS,
        KITTI_SPLITS,
        KITTIPairs,
        read_kitti_calib,
        read_kitti_list,
        read_kitti_poses,
        select_kitti_pairs,
        write_kitti_list,
    )
    from .pair_files import MANIFEST_COLUMNS, NPZ_KEYS, PairFiles
    from .scan_pairs import ScanPairs, overlap_ratio
    from .synthetic import KINECT_NOISE, SyntheticScenes, render_depth
    from .threedmatch import THREEDMATCH_LAYOUTS, THREEDMATCH_PAIR_LISTS, ThreeDMatchPairList, ThreeDMatchPairs

_LAZY = {
    "ScanPairs": "scan_pairs", "overlap_ratio": "scan_pairs",
    "SyntheticScenes": "synthetic", "KINECT_NOISE": "synthetic", "render_depth": "synthetic",
    "ThreeDMatchPairs": "threedmatch", "THREEDMATCH_LAYOUTS": "threedmatch",
    "ThreeDMatchPairList": "threedmatch", "THREEDMATCH_PAIR_LISTS": "threedmatch",
    "KITTIPairs": "kitti", "KITTI_SPLITS": "kitti", "KITTI_EXCLUDED_PAIRS": "kitti",
    "select_kitti_pairs": "kitti", "read_kitti_calib": "kitti", "read_kitti_poses": "kitti",
    "read_kitti_list": "kitti", "write_kitti_list": "kitti",
    "ETHPairs": "eth", "ETH_SCENES": "eth",
    "load_pickle": "_unpickle", "load_pth": "_unpickle",
    "RandomRotation": "augment", "RandomTransform": "augment", "GaussianNoise": "augment",
    "UniformNoise": "augment", "RandomScale": "augment", "RandomCrop": "augment", "RandomSubsample": "augment",
    "Compose": "augment", "AUGMENTATION_PRESETS": "augment", "AugmentedPairs": "augment",
    "euler_to_rotation": "augment",
    "PairBatch": "collate", "collate_pairs": "collate",
    "PairFiles": "pair_files", "NPZ_KEYS": "pair_files", "MANIFEST_COLUMNS": "pair_files",
}

__all__ = ["RegistrationPair", "SAMPLES", "load_lidar_pair", "sample_path", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
