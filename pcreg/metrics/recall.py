"""Registration recall under the benchmarks' protocols, and the papers' pose-error summary.

A *protocol* is a success criterion: a pair is registered when every threshold it sets holds (strict ``<``).
The protocols of the CAST / GeoTransformer evaluations are in `PROTOCOLS`:

| name | success when | notes |
|---|---|---|
| `3dmatch` | RMSE < 0.2 m (gt.info form) | RR per scene, then mean over the 8 scenes; the benchmark skips consecutive pairs (1279 of 1623 remain) |
| `3dlomatch` | RMSE < 0.2 m (gt.info form) | as 3dmatch (1726 of 1781 pairs remain) |
| `kitti` | RRE < 5° and RTE < 2 m | mean over pairs (555 test pairs) |
| `eth-0.3m-2deg` | RTE < 0.3 m and RRE < 2° | ETH, strictest level |
| `eth-0.3m-5deg` | RTE < 0.3 m and RRE < 5° | ETH |
| `eth-2m-5deg` | RTE < 2 m and RRE < 5° | ETH, loosest level |

``"eth"`` names the group of the three ETH levels (`PROTOCOL_GROUPS`); functions given a group return
a dict keyed by member protocol. ``protocol=None`` with explicit thresholds is the generic protocol.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Sequence

import numpy as np

from ..validation import check_bool
from ._checks import as_transforms, check_scenes, check_threshold, same_length, scene_mean
from .pose import _as_infos, rmse_3dmatch, rotation_error, translation_error

__all__ = [
    "RecallProtocol",
    "PROTOCOLS",
    "PROTOCOL_GROUPS",
    "PoseErrorSummary",
    "registration_recall",
    "pose_error_summary",
]


@dataclass(frozen=True)
class RecallProtocol:
    """A registration benchmark's success criterion.

    A pair succeeds when every threshold that is not None holds, each with a strict ``<``.

    Attributes:
        name: registry key (e.g. ``"kitti"``), or ``"custom"``.
        rre_threshold: maximum relative rotation error, degrees (`rotation_error`).
        rte_threshold: maximum relative translation error, metres (`translation_error`).
        rmse_threshold: maximum 3DMatch RMSE, metres (`rmse_3dmatch`; needs the gt.info matrices).
        per_scene: the benchmark averages recall per scene and then over scenes (pass ``scenes=``).
        skip_consecutive: the benchmark leaves out consecutive fragment pairs (``j - i == 1``); selecting
            pairs is the caller's job.
        description: one line for tables and reports.
    """

    name: str
    rre_threshold: float | None = None
    rte_threshold: float | None = None
    rmse_threshold: float | None = None
    per_scene: bool = False
    skip_consecutive: bool = False
    description: str = ""

    def __post_init__(self):
        for field in ("rre_threshold", "rte_threshold", "rmse_threshold"):
            check_threshold(getattr(self, field), field, allow_none=True)
        if self.rre_threshold is None and self.rte_threshold is None and self.rmse_threshold is None:
            raise ValueError(
                f"protocol {self.name!r} needs at least one of rre_threshold, rte_threshold, rmse_threshold"
            )


PROTOCOLS: dict[str, RecallProtocol] = {
    "3dmatch": RecallProtocol(
        "3dmatch", rmse_threshold=0.2, per_scene=True, skip_consecutive=True,
        description="3DMatch: RMSE (gt.info covariance form) < 0.2 m; RR per scene, then over scenes",
    ),
    "3dlomatch": RecallProtocol(
        "3dlomatch", rmse_threshold=0.2, per_scene=True, skip_consecutive=True,
        description="3DLoMatch: RMSE (gt.info covariance form) < 0.2 m; RR per scene, then over scenes",
    ),
    "kitti": RecallProtocol(
        "kitti", rre_threshold=5.0, rte_threshold=2.0,
        description="KITTI odometry: RRE < 5 deg and RTE < 2 m; mean over pairs",
    ),
    "eth-0.3m-2deg": RecallProtocol(
        "eth-0.3m-2deg", rre_threshold=2.0, rte_threshold=0.3, description="ETH: RTE < 0.3 m and RRE < 2 deg"
    ),
    "eth-0.3m-5deg": RecallProtocol(
        "eth-0.3m-5deg", rre_threshold=5.0, rte_threshold=0.3, description="ETH: RTE < 0.3 m and RRE < 5 deg"
    ),
    "eth-2m-5deg": RecallProtocol(
        "eth-2m-5deg", rre_threshold=5.0, rte_threshold=2.0, description="ETH: RTE < 2 m and RRE < 5 deg"
    ),
}
"""The benchmark protocols, keyed by name. Thresholds are in degrees (RRE) and metres (RTE, RMSE)."""

PROTOCOL_GROUPS: dict[str, tuple[str, ...]] = {"eth": ("eth-0.3m-2deg", "eth-0.3m-5deg", "eth-2m-5deg")}
"""Names that stand for several protocols reported together; functions return a dict keyed by member."""


@dataclass(frozen=True)
class PoseErrorSummary:
    """What the papers report for one protocol: recall, and RRE/RTE statistics over the successful pairs.

    Attributes:
        protocol: protocol name (``"custom"`` for explicit thresholds).
        recall: registration recall in [0, 1] (per scene, then over scenes, when scenes were given).
        rre_mean, rre_median: RRE (degrees) over the successful pairs; NaN when none succeeded.
        rte_mean, rte_median: RTE (input units, metres) over the successful pairs; NaN when none succeeded.
        num_pairs: number of pairs scored.
        num_successes: number of successful pairs.
    """

    protocol: str
    recall: float
    rre_mean: float
    rre_median: float
    rte_mean: float
    rte_median: float
    num_pairs: int
    num_successes: int

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (for tables and JSON)."""
        return asdict(self)


def _resolve(protocol: Any, rre_threshold: Any, rte_threshold: Any, rmse_threshold: Any) -> tuple[list[RecallProtocol], bool]:
    """Protocols to evaluate, and whether the caller named a group (dict results)."""
    overrides = {
        "rre_threshold": check_threshold(rre_threshold, "rre_threshold", allow_none=True),
        "rte_threshold": check_threshold(rte_threshold, "rte_threshold", allow_none=True),
        "rmse_threshold": check_threshold(rmse_threshold, "rmse_threshold", allow_none=True),
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if protocol is None:
        if not overrides:
            raise ValueError(
                "give a protocol (one of " + ", ".join(map(repr, (*PROTOCOLS, *PROTOCOL_GROUPS)))
                + ") or at least one of rre_threshold, rte_threshold, rmse_threshold"
            )
        return [RecallProtocol("custom", **overrides)], False
    if isinstance(protocol, RecallProtocol):
        return [replace(protocol, **overrides)], False
    if not isinstance(protocol, str):
        raise TypeError(
            f"protocol must be a protocol name (str), a RecallProtocol or None, got {type(protocol).__name__}"
        )
    key = protocol.lower()
    if key in PROTOCOL_GROUPS:
        if overrides:
            raise ValueError(
                f"protocol {protocol!r} is a group of {len(PROTOCOL_GROUPS[key])} protocols "
                f"({', '.join(PROTOCOL_GROUPS[key])}); thresholds cannot override a group, name one member instead"
            )
        return [PROTOCOLS[m] for m in PROTOCOL_GROUPS[key]], True
    if key not in PROTOCOLS:
        raise ValueError(
            f"protocol must be one of {', '.join(map(repr, (*PROTOCOLS, *PROTOCOL_GROUPS)))} or None "
            f"(with explicit thresholds); got {protocol!r}"
        )
    return [replace(PROTOCOLS[key], **overrides)], False


def _prepare(T_est: Any, T_gt: Any, infos: Any, scenes: Any, protocols: list[RecallProtocol],
             failed: Any = None):
    Te, _ = as_transforms(T_est, "T_est")
    Tg, _ = as_transforms(T_gt, "T_gt")
    same_length(Te, "T_est", Tg, "T_gt")
    n = Te.shape[0]
    if failed is None:
        failed = np.zeros(n, dtype=bool)
    else:
        arr = np.asarray(failed)
        if arr.dtype != bool or arr.shape != (n,):
            raise ValueError(f"failed must be a bool array of shape (B,) = ({n},), one flag per pair, got "
                             f"{arr.dtype} {arr.shape}")
        failed = arr
    S = None
    if any(p.rmse_threshold is not None for p in protocols):
        if infos is None:
            names = ", ".join(repr(p.name) for p in protocols if p.rmse_threshold is not None)
            raise ValueError(
                f"protocol {names} scores pairs by the 3DMatch RMSE, which needs infos: the (B, 6, 6) gt.info "
                "matrices, one per pair (read them with pcreg.metrics.read_gt_info)"
            )
        S, _ = _as_infos(infos, "infos")
        same_length(Te, "T_est", S, "infos")
    elif infos is not None:
        S, _ = _as_infos(infos, "infos")  # validated, unused
        same_length(Te, "T_est", S, "infos")
        S = None
    scene_list = None if scenes is None else check_scenes(scenes, n)
    rre = np.atleast_1d(rotation_error(Te, Tg))
    rte = np.atleast_1d(translation_error(Te, Tg))
    err_rmse = None if S is None else np.atleast_1d(rmse_3dmatch(Te, Tg, S))
    return rre, rte, err_rmse, scene_list, failed


def _success(p: RecallProtocol, rre: np.ndarray, rte: np.ndarray, err_rmse: np.ndarray | None,
             failed: np.ndarray) -> np.ndarray:
    ok = ~failed
    if p.rre_threshold is not None:
        ok &= rre < p.rre_threshold
    if p.rte_threshold is not None:
        ok &= rte < p.rte_threshold
    if p.rmse_threshold is not None:
        ok &= err_rmse < p.rmse_threshold
    return ok


def registration_recall(
    T_est: Any,
    T_gt: Any,
    protocol: str | RecallProtocol | None = None,
    *,
    rre_threshold: float | None = None,
    rte_threshold: float | None = None,
    rmse_threshold: float | None = None,
    infos: Any = None,
    scenes: Sequence[Any] | None = None,
    failed: Any = None,
    return_mask: bool = False,
) -> float | tuple[float, np.ndarray] | dict[str, float] | tuple[dict[str, float], dict[str, np.ndarray]]:
    r"""Registration recall: the fraction of pairs registered under a benchmark's protocol.

    $\mathrm{RR} = \frac{1}{B}\sum_b \mathbb{1}[\text{pair } b \text{ succeeds}]$, where success is
    ``RMSE < 0.2 m`` (3DMatch/3DLoMatch, `rmse_3dmatch` with the gt.info matrices), ``RRE < 5° and
    RTE < 2 m`` (KITTI), or one of the three ETH levels (see `PROTOCOLS`). With ``scenes``, recall is
    averaged per scene and then over scenes, $\mathrm{RR} = \frac{1}{|S|}\sum_s \frac{1}{|P_s|}\sum_{b \in P_s}
    \mathbb{1}[\cdot]$, as the 3DMatch benchmark reports it.

    Choosing the pairs is the caller's business: the 3DMatch/3DLoMatch benchmarks leave out consecutive
    fragments (``j - i == 1``) before scoring.

    Args:
        T_est: estimated rigid transforms (B, 4, 4) (or one (4, 4)).
        T_gt: ground-truth transforms, one per estimate.
        protocol: a name in `PROTOCOLS` (case-insensitive), the group ``"eth"``, a
            `RecallProtocol`, or None for the generic protocol built from the thresholds below.
        rre_threshold: degrees; replaces the protocol's RRE threshold, or adds the condition.
        rte_threshold: metres; replaces or adds the RTE condition.
        rmse_threshold: metres; replaces or adds the 3DMatch RMSE condition (needs ``infos``).
        infos: gt.info matrices (B, 6, 6), needed when an RMSE threshold applies.
        scenes: one scene label per pair; when given, recall is averaged per scene then over scenes.
        failed: (B,) bool, True for a pair whose registration failed outright (the method raised): it counts
            in the denominator and never succeeds, whatever its ``T_est`` (any rigid transform, e.g. the
            identity).
        return_mask: also return the per-pair success mask.

    Returns:
        The recall, a float in [0, 1]; with ``return_mask``, ``(recall, mask)`` with ``mask`` a bool
            numpy array (B,); for the group ``"eth"``, a dict mapping each member name to its recall
            (and a dict of masks).

    Shape:
        T_est, T_gt: (B, 4, 4) or (4, 4). infos: (B, 6, 6). scenes: (B,).

    Raises:
        ValueError: unknown protocol (listing the valid ones), no threshold at all, threshold <= 0,
            missing ``infos`` for an RMSE protocol, mismatched lengths, NaN/inf, non-rigid transforms.
        TypeError: a protocol that is neither a str, a RecallProtocol nor None; unhashable scene labels.

    Examples:
        >>> import numpy as np
        >>> T_gt = np.stack([np.eye(4)] * 4)
        >>> T_est = T_gt.copy(); T_est[:, 0, 3] = [0.1, 1.0, 2.5, 3.0]   # RTE 0.1, 1, 2.5, 3 m
        >>> registration_recall(T_est, T_gt, "kitti")
        0.5
        >>> registration_recall(T_est, T_gt, rte_threshold=0.5)
        0.25
    """
    protocols, group = _resolve(protocol, rre_threshold, rte_threshold, rmse_threshold)
    return_mask = check_bool(return_mask, "return_mask")
    rre, rte, err_rmse, scene_list, failed = _prepare(T_est, T_gt, infos, scenes, protocols, failed)
    recalls, masks = {}, {}
    for p in protocols:
        mask = _success(p, rre, rte, err_rmse, failed)
        recalls[p.name] = scene_mean(mask, scene_list)
        masks[p.name] = mask
    if group:
        return (recalls, masks) if return_mask else recalls
    (name,) = recalls
    return (recalls[name], masks[name]) if return_mask else recalls[name]


def pose_error_summary(
    T_est: Any,
    T_gt: Any,
    protocol: str | RecallProtocol | None = None,
    *,
    rre_threshold: float | None = None,
    rte_threshold: float | None = None,
    rmse_threshold: float | None = None,
    infos: Any = None,
    scenes: Sequence[Any] | None = None,
    failed: Any = None,
) -> PoseErrorSummary | dict[str, PoseErrorSummary]:
    """The papers' summary: registration recall plus RRE/RTE mean and median over the successful pairs.

    CAST and GeoTransformer average RRE and RTE **only over the pairs that pass the protocol** (averaging over
    all pairs, as GeoTransformer's ``test.py`` does, gives different numbers; GeoTransformer issue #40).
    Recall follows `registration_recall` (per scene, then over scenes, when ``scenes`` is given); the
    RRE/RTE statistics pool all successful pairs.

    Args:
        T_est: estimated rigid transforms (B, 4, 4) (or one (4, 4)).
        T_gt: ground-truth transforms, one per estimate.
        protocol: as in `registration_recall`.
        rre_threshold: as in `registration_recall`.
        rte_threshold: as in `registration_recall`.
        rmse_threshold: as in `registration_recall`.
        infos: as in `registration_recall`.
        scenes: one scene label per pair; recall is then averaged per scene, then over scenes.
        failed: as in `registration_recall`: pairs that count as failures whatever their estimate.

    Returns:
        A `PoseErrorSummary` (means and medians are NaN when no pair succeeded); for the group
            ``"eth"``, a dict mapping each member name to its `PoseErrorSummary`.

    Shape:
        T_est, T_gt: (B, 4, 4) or (4, 4). infos: (B, 6, 6). scenes: (B,).

    Raises:
        ValueError, TypeError: as `registration_recall`.

    Examples:
        >>> import numpy as np
        >>> T_gt = np.stack([np.eye(4)] * 3)
        >>> T_est = T_gt.copy(); T_est[:, 0, 3] = [0.2, 0.4, 5.0]
        >>> s = pose_error_summary(T_est, T_gt, "kitti")
        >>> round(s.recall, 4), round(s.rte_mean, 6), s.num_successes
        (0.6667, 0.3, 2)
    """
    protocols, group = _resolve(protocol, rre_threshold, rte_threshold, rmse_threshold)
    rre, rte, err_rmse, scene_list, failed = _prepare(T_est, T_gt, infos, scenes, protocols, failed)
    out = {}
    for p in protocols:
        mask = _success(p, rre, rte, err_rmse, failed)
        k = int(mask.sum())

        def stat(f, v):
            return float(f(v[mask])) if k else float("nan")

        out[p.name] = PoseErrorSummary(
            protocol=p.name,
            recall=scene_mean(mask, scene_list),
            rre_mean=stat(np.mean, rre),
            rre_median=stat(np.median, rre),
            rte_mean=stat(np.mean, rte),
            rte_median=stat(np.median, rte),
            num_pairs=int(mask.size),
            num_successes=k,
        )
    if group:
        return out
    (name,) = out
    return out[name]
