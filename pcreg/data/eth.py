"""ETH (Pomerleau et al.) outdoor registration pairs, as CAST evaluates them: :class:`ETHPairs`.

Layout (the four-scene ETH test set distributed with PerfectMatch / SpinNet / CAST)::

    <root>/<scene>/gt.log                blocks "i j n" + 4x4 matrix mapping Hokuyo_j into Hokuyo_i
    <root>/<scene>/Hokuyo_<i>.ply        (or .pcd, .npy: any format pcreg.io.read_points reads)

As in 3DMatch's ``gt.log`` (read with :func:`pcreg.metrics.read_gt_log`), target = scan ``i``, source =
scan ``j``, and the matrix is ``T_target_source``.

Examples:
    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> from pcreg.io import write_points
    >>> from pcreg.data.eth import ETHPairs
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> pts = np.random.default_rng(0).uniform(0, 10, (200, 3))
    >>> for k in range(2):
    ...     _ = write_points(root / "gazebo_summer" / f"Hokuyo_{k}.ply", pts)
    >>> eye = "\\n".join(" ".join(str(float(r == c)) for c in range(4)) for r in range(4))
    >>> _ = (root / "gazebo_summer" / "gt.log").write_text(f"0 1 2\\n{eye}\\n")
    >>> pairs = ETHPairs(root, scenes=["gazebo_summer"])
    >>> len(pairs), pairs[0].name
    (1, 'gazebo_summer:0-1')
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .threedmatch import _BenchmarkPairs, _check_root

__all__ = ["ETHPairs", "ETH_SCENES"]

ETH_SCENES = ("gazebo_summer", "gazebo_winter", "wood_autmn", "wood_summer")
"""The four ETH test scenes (``wood_autmn`` is spelled as in the published folders)."""

_EXTENSIONS = (".ply", ".pcd", ".npy")
_LAYOUT_HELP = """\
  <root>/<scene>/gt.log          (blocks 'i j n' + 4x4, mapping Hokuyo_j into Hokuyo_i)
  <root>/<scene>/Hokuyo_<i>.ply  (or .pcd / .npy)"""


class ETHPairs(_BenchmarkPairs):
    """The ETH test pairs ``Hokuyo_i`` / ``Hokuyo_j`` of each scene's ``gt.log``, loaded lazily.

    Each item: target = ``Hokuyo_i``, source = ``Hokuyo_j``, ``T_target_source`` the ``gt.log`` matrix,
    ``name`` ``"<scene>:<i>-<j>"``, ``overlap`` None, extras ``scene``, ``target_id``, ``source_id``. Clouds are
    optionally voxelized (``voxel_size``; CAST's KITTI-trained model runs ETH at 0.2 m) and cut to a seeded
    random subset of ``max_points``, in that order. The scan files are found when the pairs are read (the first
    of ``.ply``, ``.pcd``, ``.npy`` present for each scan).

    Args:
        root: folder holding one sub-folder per scene.
        scenes: scene names to read (default :data:`ETH_SCENES`), in this order.
        voxel_size: voxel edge (m) for subsampling each cloud on load, None for none.
        max_points: keep at most this many points per cloud (seeded random subset), None for all.
        random_state: seed of the ``max_points`` subsets (None: fresh entropy fixed at construction).

    Attributes:
        scenes: the scenes read.
        metadata: one dict per pair (``name, scene, target_id, source_id, target_file, source_file,
            T_target_source``).

    Shape:
        Each item: source (N, 3), target (M, 3) float64, ``T_target_source`` (4, 4).

    Raises:
        FileNotFoundError: missing root, scene folder, ``gt.log`` or scan file (the message shows the layout).
        ValueError: malformed ``gt.log``, bad parameters.
        TypeError: wrong argument types.

    Examples:
        >>> import tempfile, pathlib
        >>> import numpy as np
        >>> from pcreg.data.eth import ETHPairs
        >>> root = pathlib.Path(tempfile.mkdtemp()); (root / "wood_summer").mkdir()
        >>> pts = np.random.default_rng(0).uniform(0, 10, (500, 3))
        >>> np.save(root / "wood_summer" / "Hokuyo_0.npy", pts); np.save(root / "wood_summer" / "Hokuyo_3.npy", pts)
        >>> eye = "\\n".join(" ".join(str(float(r == c)) for c in range(4)) for r in range(4))
        >>> _ = (root / "wood_summer" / "gt.log").write_text(f"0 3 4\\n{eye}\\n")
        >>> ETHPairs(root, scenes=["wood_summer"], max_points=100, random_state=0)[-1].source.shape
        (100, 3)
    """

    _extra_keys = ("scene", "target_id", "source_id")
    _layout_help = _LAYOUT_HELP

    def __init__(
        self,
        root: str | os.PathLike,
        scenes: Any = ETH_SCENES,
        *,
        voxel_size: float | None = None,
        max_points: int | None = None,
        random_state: Any = None,
    ) -> None:
        from ..metrics import read_gt_log

        self.root = _check_root(root, "ETH", _LAYOUT_HELP)
        if isinstance(scenes, str):
            scenes = (scenes,)
        try:
            self.scenes = tuple(scenes)
        except TypeError:
            raise TypeError(f"scenes must be a scene name or a list of them, got {scenes!r}") from None
        if not self.scenes or not all(isinstance(s, str) and s for s in self.scenes):
            raise ValueError(f"scenes must be non-empty scene names, e.g. {ETH_SCENES}; got {scenes!r}")
        self._init_sampling(voxel_size, max_points, random_state)
        records = []
        for scene in self.scenes:
            log = self.root / scene / "gt.log"
            if not log.is_file():
                raise FileNotFoundError(f"ETH scene {scene!r}: {str(log)!r} does not exist; expected\n{_LAYOUT_HELP}")
            for (i, j), T in read_gt_log(log).items():
                records.append(dict(
                    name=f"{scene}:{i}-{j}", scene=scene, target_id=i, source_id=j,
                    target_file=_scan_file(self.root / scene, i), source_file=_scan_file(self.root / scene, j),
                    T_target_source=T,
                ))
        self._records = records

    def __repr__(self) -> str:
        return (f"ETHPairs(root={str(self.root)!r}, scenes={list(self.scenes)}, {len(self)} pairs, "
                f"voxel_size={self.voxel_size}, max_points={self.max_points})")


def _scan_file(scene_dir: Path, i: int) -> Path:
    for ext in _EXTENSIONS:
        p = scene_dir / f"Hokuyo_{i}{ext}"
        if p.is_file():
            return p
    raise FileNotFoundError(
        f"ETH scan {str(scene_dir / f'Hokuyo_{i}.ply')!r} (or .pcd / .npy) does not exist; expected\n{_LAYOUT_HELP}"
    )
