"""Test-time views: register a pair from several turned starts, refine each pose, keep the one most agree on."""

from __future__ import annotations

import math
import time
from typing import Sequence

import numpy as np

from ..geometry import axis_angle_to_rotation, invert_transform, make_transform, rotation_angle
from ..validation import check_bool, check_scalar
from .base import BaseRegistrator, RegistrationResult, check_voxel_size, resolve_voxel_size

__all__ = ["VotingRegistrator", "pose_agreement"]


class VotingRegistrator(BaseRegistrator):
    """Register a pair from several starting orientations and return the pose most of the views agree on.

    The views are: the pair as given; the source turned about its centroid by ``+turn_angle`` and
    ``-turn_angle`` degrees about each axis in ``axes`` (then passed to ``registrator`` as ``init``); and,
    with ``swap``, the swapped pair (the target registered onto the source, inverted). Each view's pose is
    refined by ``refiner`` from that pose. A view's *support* is the number of views (itself included) whose
    refined pose is within ``rotation_tolerance`` degrees and ``translation_tolerance`` of its own; the most
    supported pose wins, ties going to the higher fitness (the fraction of source points with a target point
    within ``translation_tolerance``).

    A learned estimator sees only the range of orientations it was trained on, so its answer depends on
    where it starts; a correct pose is found from more of the starts, and correct poses agree with each
    other while wrong ones scatter. It costs ``1 + 2 len(axes) + swap`` times the registrator and refiner
    (8 by default). Measured on the shipped MT-PCR in ``docs/benchmarks.md``.

    Args:
        registrator: the Registrator run on every view (it must use ``init``, as MT-PCR does; a global
            method that ignores it gives every turned view the same answer).
        refiner: refines each view's pose from it (e.g. an :class:`ICPRegistrator`), or None.
        turn_angle: degrees, in (0, 180]. The default 90 was chosen among 45, 90 and 135 on the validation
            pairs of ``scripts/validate_shipped_model.py`` with the recommended weights (MT-PCR + ICP
            successes over its three bands, 144 pairs: 58, 61, 56; one run 48).
        axes: the axes to turn about: a string of distinct letters from ``"xyz"`` (``""``: no turns).
        swap: add the swapped pair as a view.
        rotation_tolerance: degrees; two poses agree within it (and ``translation_tolerance``).
        translation_tolerance: in the clouds' units; None takes the refiner's ``voxel_size``.
        verbose: progress bar in ``predict_many`` when > 0.

    ``register`` returns the winning view's refined result, with ``info["views"]`` (per view: ``name``,
    ``transformation`` before and ``refined`` after the refiner, ``support``, ``fitness``),
    ``info["chosen"]`` (the winner's name), ``info["steps"]`` (the winner's ``registrator`` and ``refiner``
    results, the swapped view's turned back to this pair, so :func:`~pcreg.registration.evaluate` scores its
    correspondences) and ``info["timings"]`` (``views``, ``vote``).

    Shape:
        source (N, 3), target (M, 3), ``init`` and the result's ``transformation`` (4, 4); ``info["views"]``
        poses (4, 4) each.

    Examples:
        >>> import numpy as np
        >>> from pcreg.geometry import make_transform, random_rotation
        >>> from pcreg.registration import ICPRegistrator, VotingRegistrator
        >>> rng = np.random.default_rng(0)
        >>> source = rng.uniform(0, 1, (400, 3)) * [1.0, 0.6, 0.3]
        >>> T = make_transform(random_rotation(rng, 10.0), [0.05, 0.0, 0.02])
        >>> target = source @ T[:3, :3].T + T[:3, 3]
        >>> vote = VotingRegistrator(ICPRegistrator(voxel_size=0.05), axes="z", swap=True, turn_angle=20.0,
        ...                          translation_tolerance=0.01)
        >>> result = vote.register(source, target)
        >>> [v["name"] for v in result.info["views"]]
        ['given', 'z+', 'z-', 'swap']
        >>> [v["support"] for v in result.info["views"]], result.info["chosen"]
        ([4, 4, 4, 4], 'given')
        >>> from pcreg.metrics import rotation_error
        >>> bool(rotation_error(result.transformation, T) < 0.5)
        True
    """

    def __init__(
        self,
        registrator: BaseRegistrator,
        refiner: BaseRegistrator | None = None,
        *,
        turn_angle: float = 90.0,
        axes: str = "xyz",
        swap: bool = True,
        rotation_tolerance: float = 2.0,
        translation_tolerance: float | None = None,
        verbose: int = 0,
    ):
        self.registrator = registrator
        self.refiner = refiner
        self.turn_angle = turn_angle
        self.axes = axes
        self.swap = swap
        self.rotation_tolerance = rotation_tolerance
        self.translation_tolerance = translation_tolerance
        self.verbose = verbose

    # -- parameters ------------------------------------------------------------------------------------

    def _validate_params(self) -> None:
        if not isinstance(self.registrator, BaseRegistrator):
            raise TypeError(f"registrator must be a pcreg Registrator, got {type(self.registrator).__name__}")
        if self.refiner is not None and not isinstance(self.refiner, BaseRegistrator):
            raise TypeError(f"refiner must be a pcreg Registrator or None, got {type(self.refiner).__name__}")
        check_scalar(self.turn_angle, "turn_angle", min=0.0, max=180.0, include_min=False)
        if not isinstance(self.axes, str) or set(self.axes) - set("xyz") or len(set(self.axes)) != len(self.axes):
            raise ValueError(f"axes must be a string of distinct letters from 'xyz' (e.g. 'xyz', 'z' or ''), "
                             f"got {self.axes!r}")
        check_bool(self.swap, "swap")
        check_scalar(self.rotation_tolerance, "rotation_tolerance", min=0.0, include_min=False)
        self._tolerance()

    def _tolerance(self, source: np.ndarray | None = None, target: np.ndarray | None = None) -> float | None:
        """The translation tolerance for the pair ``source``, ``target``: the refiner's ``voxel_size`` when
        None (``"auto"``: the pair's estimate). Without a pair it only validates (and returns None)."""
        if self.translation_tolerance is not None:
            return check_scalar(self.translation_tolerance, "translation_tolerance", min=0.0, include_min=False)
        voxel = getattr(self.refiner, "voxel_size", None)
        if voxel is None:
            raise ValueError("translation_tolerance is None and the refiner has no voxel_size to take it from: "
                             "pass translation_tolerance (a length in the clouds' units, e.g. one voxel)")
        check_voxel_size(voxel, "refiner.voxel_size", allow_none=False)
        return None if source is None else resolve_voxel_size(voxel, source, target)

    def view_names(self) -> list[str]:
        """The views' names, in the order they run: ``"given"``, ``"x+"``, ``"x-"``, ..., ``"swap"``."""
        self._validate_params()
        return ["given", *(f"{a}{s}" for a in self.axes for s in "+-"), *(["swap"] if self.swap else [])]

    # -- registration ----------------------------------------------------------------------------------

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        from ..metrics import evaluate_registration

        tolerance = self._tolerance(source, target)
        start = np.eye(4) if init is None else init
        centroid = source.mean(axis=0) @ start[:3, :3].T + start[:3, 3]
        t0 = time.perf_counter()
        views = []
        for name in self.view_names():
            if name == "swap":
                raw = _unswapped(self.registrator.register(
                    target, source, init=None if init is None else invert_transform(init)))
            else:
                raw = self.registrator.register(
                    source, target, init=init if name == "given" else _turned(name, self.turn_angle, centroid) @ start)
            refined = None if self.refiner is None else self.refiner.register(source, target, init=raw.transformation)
            final = (raw if refined is None else refined).transformation
            views.append({"name": name, "raw": raw, "refined": refined, "final": final,
                          "fitness": evaluate_registration(source, target, final, tolerance)[0]})
        t1 = time.perf_counter()
        support = pose_agreement(np.stack([v["final"] for v in views]), self.rotation_tolerance,
                                 tolerance).sum(axis=1)
        best = max(range(len(views)), key=lambda i: (support[i], views[i]["fitness"], -i))
        t2 = time.perf_counter()
        chosen = views[best]
        info = {
            "views": [{"name": v["name"], "transformation": v["raw"].transformation, "refined": v["final"],
                       "support": int(s), "fitness": float(v["fitness"])} for v, s in zip(views, support)],
            "chosen": chosen["name"],
            "steps": {"registrator": chosen["raw"]} | ({} if chosen["refined"] is None
                                                       else {"refiner": chosen["refined"]}),
            "timings": {"views": t1 - t0, "vote": t2 - t1},
        }
        r = chosen["raw"] if chosen["refined"] is None else chosen["refined"]
        return RegistrationResult(r.transformation, r.fitness, r.inlier_rmse, r.correspondences, r.converged,
                                  {**r.info, **info})


def _unswapped(result: RegistrationResult) -> RegistrationResult:
    """A result of the swapped pair (target onto source) turned into one of the pair: the inverse pose, and
    correspondences (index pairs, ``keypoint_correspondences``, ``coarse_correspondences``) with the sides
    exchanged."""
    info = dict(result.info)
    for key in ("keypoint_correspondences", "coarse_correspondences"):
        if isinstance(info.get(key), dict) and {"source", "target"} <= set(info[key]):
            info[key] = {**info[key], "source": info[key]["target"], "target": info[key]["source"]}
    return RegistrationResult(invert_transform(result.transformation), result.fitness, result.inlier_rmse,
                              np.asarray(result.correspondences)[:, ::-1], result.converged, info)


def _turned(name: str, angle: float, centroid: np.ndarray) -> np.ndarray:
    """(4, 4) turn of ``angle`` degrees about the axis named ``name[0]``, sign ``name[1]``, through ``centroid``."""
    axis = np.zeros(3)
    axis["xyz".index(name[0])] = math.radians(angle) * (1.0 if name[1] == "+" else -1.0)
    R = axis_angle_to_rotation(axis)
    return make_transform(R, centroid - R @ centroid)


def pose_agreement(poses: Sequence[np.ndarray] | np.ndarray, rotation_tolerance: float,
              translation_tolerance: float) -> np.ndarray:
    """Which pairs of rigid poses agree: rotation angle between them and translation distance both below the bounds.

    Args:
        poses: (P, 4, 4) rigid transforms.
        rotation_tolerance: degrees.
        translation_tolerance: in the poses' units.

    Returns:
        (P, P) bool, symmetric, True on the diagonal.

    Examples:
        >>> import numpy as np
        >>> from pcreg.registration.voting import pose_agreement
        >>> a, b = np.eye(4), np.eye(4)
        >>> b[0, 3] = 0.5
        >>> pose_agreement(np.stack([a, b, a]), 1.0, 0.1).astype(int)
        array([[1, 0, 1],
               [0, 1, 0],
               [1, 0, 1]])
    """
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (P, 4, 4), got {P.shape}")
    rot = check_scalar(rotation_tolerance, "rotation_tolerance", min=0.0, include_min=False)
    trans = check_scalar(translation_tolerance, "translation_tolerance", min=0.0, include_min=False)
    R, t = P[:, :3, :3], P[:, :3, 3]
    relative = np.einsum("aji,bjk->abik", R, R).reshape(-1, 3, 3)  # R_a^T R_b
    angle = np.asarray(rotation_angle(relative)).reshape(len(P), len(P))
    dist = np.linalg.norm(t[:, None] - t[None], axis=-1)
    return (angle < rot) & (dist < trans)
