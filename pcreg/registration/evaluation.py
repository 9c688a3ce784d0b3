"""Benchmarking a Registrator: :func:`evaluate` registers pairs with ground truth and reports the papers' metrics.

The metrics (see :mod:`pcreg.metrics` and the CAST / MT-PCR evaluation):

- **RR**, registration recall, under one or several protocols (default: RRE < 15° and RTE < 0.3 input
  units, like :meth:`BaseRegistrator.score`; ``protocol="kitti"``, ``"3dmatch"``, ``"eth"``, ...).
- **RRE / RTE** mean and median, both over the pairs that pass the protocol (what the papers report) and
  over all pairs (keys ending in ``_all``).
- **IR@n**, inlier ratio of the ``n`` most confident correspondences (of those with confidence above 0.1 of
  the maximum), where a correspondence is an inlier when its residual under the ground truth is below
  ``inlier_threshold``; **FMR@n**, the fraction of pairs with IR@n > ``fmr_threshold`` (default 0.05).
  ``n = "all"`` (:data:`ALL_CORRESPONDENCES`) scores every correspondence above the relative confidence: the
  IR and FMR of the CAST / MT-PCR evaluators (``engine/evaluator.py``).
- **PIR / PMR**, the inlier ratio of the coarse (node) correspondences and the fraction of pairs with
  PIR > 0.2, for methods that report coarse correspondences (MT-PCR); NaN otherwise.
- Time per pair (median and mean of the ``register`` call) and the number of failures (``converged=False``).

A pair whose ``register`` raises is recorded with its error (``record["error"]``, counted in
``summary["errors"]``) and scored as a failure under every protocol; the evaluation goes on with the next pair.

Named conventions (:data:`EVALUATION_CONVENTIONS`, ``convention=``) reproduce a paper's evaluation code on
3DMatch / 3DLoMatch: its pair list, its FMR threshold and its IR definition:

| convention | 3DMatch pairs | FMR: IR > | IR over |
|---|---|---|---|
| `cast` | 1279 (8 scenes, non-consecutive) | 0.05 | every correspondence with confidence > 0.1 x max |
| `mtpcr` | 830 (7 scenes: no 7-scenes-redkitchen; non-consecutive) | 0.1 | the same |

Which correspondences are scored: ``info["keypoint_correspondences"]`` (points and confidences, as
:class:`~pcreg.registration.MTPCRRegistrator` reports them) when a result or one of its pipeline steps has them;
otherwise the result's ``correspondences`` index pairs into the input clouds, all with confidence 1 (classical
methods: for FPFH-RANSAC the correspondences its estimate rests on, for ICP the final nearest-neighbour pairs).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..data.threedmatch import THREEDMATCH_PAIR_LISTS, ThreeDMatchPairs
from ..exceptions import describe_error
from ..validation import check_bool, check_scalar, check_transform
from .base import (DEFAULT_RRE_THRESHOLD, DEFAULT_RTE_THRESHOLD, BaseRegistrator, RegistrationResult, _pair_arrays,
                   as_points, using_voxel_size)

__all__ = [
    "evaluate",
    "EvaluationReport",
    "EvaluationConvention",
    "EVALUATION_CONVENTIONS",
    "DEFAULT_NUM_CORRESPONDENCES",
    "ALL_CORRESPONDENCES",
    "DEFAULT_INLIER_THRESHOLD",
    "MIN_RELATIVE_CONFIDENCE",
    "FMR_THRESHOLD",
    "PMR_THRESHOLD",
]

DEFAULT_NUM_CORRESPONDENCES: tuple[int, ...] = (250, 500, 1000, 2500, 5000)
"""CAST's IR@n / FMR@n correspondence counts."""

DEFAULT_INLIER_THRESHOLD = 0.1
"""Residual below which a correspondence is an inlier, in the data's units (0.1 m: the 3DMatch convention)."""

MIN_RELATIVE_CONFIDENCE = 0.1
"""IR@n keeps only correspondences whose confidence exceeds this fraction of the pair's maximum (CAST)."""

FMR_THRESHOLD = 0.05
"""Default ``fmr_threshold``: a pair counts for the feature-match recall when its inlier ratio exceeds this
(CAST's ``tau_2``; the ``mtpcr`` convention uses 0.1)."""

PMR_THRESHOLD = 0.2
"""A pair counts for the patch-matching recall when its patch inlier ratio exceeds this."""

ALL_CORRESPONDENCES = "all"
"""The entry of ``num_correspondences`` that scores every correspondence whose confidence exceeds
:data:`MIN_RELATIVE_CONFIDENCE` times the pair's maximum (no top-n cut): the IR of the CAST / MT-PCR
evaluators. Its keys in the report are ``"all"``."""


@dataclass(frozen=True)
class EvaluationConvention:
    """How one paper's code evaluates 3DMatch / 3DLoMatch: pairs, thresholds and IR definition.

    :func:`evaluate` applies a convention's values wherever the matching argument is left at None; an
    explicit argument wins (and the report's ``settings`` says what was used).

    Attributes:
        name: the key in :data:`EVALUATION_CONVENTIONS`.
        description: one line for reports.
        pair_list: a name of :data:`pcreg.data.threedmatch.THREEDMATCH_PAIR_LISTS`: the scenes evaluated.
        non_consecutive: leave out the consecutive fragment pairs (``j - i == 1``).
        fmr_threshold: FMR counts a pair when its IR exceeds this.
        num_correspondences: the n of IR@n / FMR@n (:data:`ALL_CORRESPONDENCES` for every confident one).
        inlier_threshold: inlier distance of IR (metres).
        min_relative_confidence: IR keeps correspondences with confidence > this times the maximum.
        pmr_threshold: PMR counts a pair when its PIR exceeds this.
        protocol: the recall protocol (``"3dmatch"``; ``"3dlomatch"`` is used for 3DLoMatch pairs).

    Examples:
        >>> EVALUATION_CONVENTIONS["mtpcr"].fmr_threshold, EVALUATION_CONVENTIONS["mtpcr"].pair_list
        (0.1, 'mtpcr')
    """

    name: str
    description: str
    pair_list: str
    fmr_threshold: float
    non_consecutive: bool = True
    num_correspondences: tuple[int | str, ...] = (ALL_CORRESPONDENCES,)
    inlier_threshold: float = DEFAULT_INLIER_THRESHOLD
    min_relative_confidence: float = MIN_RELATIVE_CONFIDENCE
    pmr_threshold: float = PMR_THRESHOLD
    protocol: str = "3dmatch"

    def __post_init__(self) -> None:
        if self.pair_list not in THREEDMATCH_PAIR_LISTS:
            raise ValueError(f"pair_list must be one of {', '.join(map(repr, THREEDMATCH_PAIR_LISTS))}; "
                             f"got {self.pair_list!r}")
        check_scalar(self.fmr_threshold, "fmr_threshold", min=0.0, max=1.0, include_min=False)
        check_scalar(self.pmr_threshold, "pmr_threshold", min=0.0, max=1.0, include_min=False)
        check_scalar(self.inlier_threshold, "inlier_threshold", min=0.0, include_min=False)
        check_scalar(self.min_relative_confidence, "min_relative_confidence", min=0.0, max=1.0)
        _check_counts(self.num_correspondences)

    def select(self, pairs: Any) -> Any:
        """``pairs`` narrowed to this convention's pair list, when it is a :class:`~pcreg.data.ThreeDMatchPairs`.

        The dataset is read again with ``pair_list`` and ``non_consecutive`` set (its other options and its
        seed kept; a ``scenes`` selection stays). Other pair sequences are returned as they are.

        Raises:
            ValueError: the dataset already uses another named pair list.
        """
        if not isinstance(pairs, ThreeDMatchPairs):
            return pairs
        if pairs.pair_list not in (None, self.pair_list):
            raise ValueError(
                f"convention {self.name!r} evaluates pair_list={self.pair_list!r}, but the pairs were read with "
                f"pair_list={pairs.pair_list!r}: read them with pair_list={self.pair_list!r} or None, or pass "
                "the thresholds without a convention"
            )
        non_consecutive = self.non_consecutive or pairs.non_consecutive
        if pairs.pair_list == self.pair_list and pairs.non_consecutive == non_consecutive:
            return pairs
        return ThreeDMatchPairs(
            pairs.root, pairs.benchmark, layout=pairs.layout, voxel_size=pairs.voxel_size,
            max_points=pairs.max_points, non_consecutive=non_consecutive, pair_list=self.pair_list,
            scenes=pairs.scene_selection, random_state=pairs.seed,
        )

_PATCH_RADIUS_FACTOR = 1.5  # default PIR radius = 1.5 * inlier_threshold (0.15 m on 3DMatch, CAST's 2 sigma_r)


# ---------------------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------------------


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return None if not math.isfinite(v) else v
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _none_to_nan(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _none_to_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_none_to_nan(v) for v in value]
    return float("nan") if value is None else value


def _fmt(value: Any, kind: str = "") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if kind == "%":
        return f"{100.0 * value:.1f} %"
    if kind == "s":
        return f"{value * 1e3:.1f} ms" if value < 1.0 else f"{value:.2f} s"
    if isinstance(value, int):
        return str(value)
    return f"{value:.4g}"


@dataclass(frozen=True)
class EvaluationReport:
    """What :func:`evaluate` measured: one record per pair and a summary.

    Attributes:
        method: the Registrator's description (its ``repr``) or the name given to :func:`evaluate`.
        records: one dict per pair: ``index``, ``name``, ``scene``, ``rre`` (degrees), ``rte`` (input units),
            ``success`` (protocol name -> bool), ``converged``, ``time`` (seconds), ``fitness``,
            ``num_correspondences``, ``inlier_ratio`` (``str(n)`` -> IR@n, NaN without correspondences),
            ``num_coarse_correspondences`` and ``patch_inlier_ratio`` (NaN when the method has none),
            ``error`` (None, or ``"ExceptionType: message"`` when ``register`` raised; the errors are NaN).
        summary: the metrics over all pairs: ``num_pairs``; ``protocols`` (name -> ``recall``,
            ``rre_mean``, ``rre_median``, ``rte_mean``, ``rte_median`` over the pairs that pass it, and
            ``num_successes``); ``rre_mean_all``, ``rre_median_all``, ``rte_mean_all``, ``rte_median_all``
            over every pair that was registered; ``inlier_ratio`` and ``feature_match_recall`` (``str(n)`` -> mean IR@n, FMR@n);
            ``patch_inlier_ratio``, ``patch_matching_recall``; ``time_median``, ``time_mean``; ``failures``;
            ``errors`` (pairs whose ``register`` raised).
        settings: what the numbers were computed with: ``convention`` (its name, or None) and
            ``convention_description``; ``benchmark``, ``pair_list`` and ``non_consecutive`` of
            :class:`~pcreg.data.ThreeDMatchPairs` (None for other pairs); ``protocols``, ``inlier_threshold``,
            ``patch_radius``, ``num_correspondences``, ``min_relative_confidence``, ``fmr_threshold``,
            ``pmr_threshold``.

    Values that do not apply are NaN in memory and ``null`` in JSON. Treat the dicts as read-only.

    Examples:
        >>> import numpy as np
        >>> from pcreg.registration import ICPRegistrator
        >>> from pcreg.registration.evaluation import evaluate
        >>> pts = np.random.default_rng(0).uniform(-1, 1, (300, 3))
        >>> T = np.eye(4); T[:3, 3] = [0.02, 0.0, 0.01]
        >>> report = evaluate(ICPRegistrator(voxel_size=0.05), [(pts, pts @ T[:3, :3].T + T[:3, 3], T)])
        >>> report.summary["protocols"]["RRE<15deg,RTE<0.3"]["recall"]
        1.0
        >>> EvaluationReport.from_dict(report.to_dict()).summary["num_pairs"]
        1
    """

    method: str
    records: tuple[dict[str, Any], ...]
    summary: dict[str, Any]
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready copy (NaN and inf become None)."""
        return _nan_to_none({"method": self.method, "settings": self.settings, "summary": self.summary,
                             "records": list(self.records)})

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "EvaluationReport":
        """Rebuild a report from :meth:`to_dict` output (None becomes NaN again).

        Raises:
            ValueError: ``data`` lacks one of ``method``, ``summary``, ``records``.
        """
        if not isinstance(data, Mapping):
            raise TypeError(f"data must be a dict written by EvaluationReport.to_dict, got {type(data).__name__}")
        missing = [k for k in ("method", "summary", "records") if k not in data]
        if missing:
            raise ValueError(f"data is not an EvaluationReport dict: it lacks {missing}")
        return cls(str(data["method"]), tuple(_none_to_nan(dict(r)) for r in data["records"]),
                   _none_to_nan(dict(data["summary"])), _none_to_nan(dict(data.get("settings", {}))))

    def to_json(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` to ``path`` as strict JSON (atomically: a temporary file, then a rename).

        Returns:
            The path written.
        """
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return target

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "EvaluationReport":
        """Read a report written by :meth:`to_json`.

        Raises:
            FileNotFoundError: no file at ``path``. ValueError: not a report.
        """
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"path {str(p)!r} does not exist or is not a file")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{str(p)!r} is not valid JSON ({exc})") from None
        return cls.from_dict(data)

    def to_markdown(self) -> str:
        """The summary as a two-column Markdown table (rows that do not apply are left out).

        The first rows state the method, the convention, the pairs (with the 3DMatch pair list) and the
        thresholds the numbers were computed with.
        """
        s, st = self.summary, self.settings
        name = " ".join(self.method.split())
        name = name if len(name) <= 100 else name[:97] + "..."
        rows: list[tuple[str, str]] = [("method", name.replace("|", "\\|"))]
        convention = "none (pcreg defaults)"
        if st.get("convention"):
            convention = str(st["convention"]) + (f": {st['convention_description']}"
                                                  if st.get("convention_description") else "")
        rows.append(("convention", convention.replace("|", "\\|")))
        pairs = str(s["num_pairs"])
        if st.get("benchmark"):
            parts = [str(st["benchmark"])]
            if st.get("pair_list"):
                parts.append(f"pair list {st['pair_list']}")
            if st.get("non_consecutive"):
                parts.append("non-consecutive")
            pairs += f" ({', '.join(parts)})"
        rows.append(("pairs", pairs))
        if "fmr_threshold" in st:
            thresholds = [f"inlier distance {_fmt(st.get('inlier_threshold'))}",
                          f"confidence > {_fmt(st.get('min_relative_confidence'))} x max",
                          f"FMR: IR > {_fmt(st['fmr_threshold'])}"]
            if not math.isnan(s["patch_inlier_ratio"]):
                thresholds += [f"PMR: PIR > {_fmt(st.get('pmr_threshold'))}",
                               f"PIR radius {_fmt(st.get('patch_radius'))}"]
            rows.append(("thresholds", ", ".join(thresholds)))
        for name, p in s["protocols"].items():
            rows.append((f"RR ({name})", _fmt(p["recall"], "%")))
            rows.append((f"RRE mean / median, successful ({name}) [deg]",
                         f"{_fmt(p['rre_mean'])} / {_fmt(p['rre_median'])}"))
            rows.append((f"RTE mean / median, successful ({name})",
                         f"{_fmt(p['rte_mean'])} / {_fmt(p['rte_median'])}"))
        rows.append(("RRE mean / median, all pairs [deg]", f"{_fmt(s['rre_mean_all'])} / {_fmt(s['rre_median_all'])}"))
        rows.append(("RTE mean / median, all pairs", f"{_fmt(s['rte_mean_all'])} / {_fmt(s['rte_median_all'])}"))
        for n, ir in s["inlier_ratio"].items():
            if not (isinstance(ir, float) and math.isnan(ir)):
                label = "IR / FMR (all confident correspondences)" if n == ALL_CORRESPONDENCES else f"IR@{n} / FMR@{n}"
                rows.append((label, f"{_fmt(ir, '%')} / {_fmt(s['feature_match_recall'][n], '%')}"))
        if not math.isnan(s["patch_inlier_ratio"]):
            rows.append(("PIR / PMR", f"{_fmt(s['patch_inlier_ratio'], '%')} / {_fmt(s['patch_matching_recall'], '%')}"))
        rows.append(("time per pair, median / mean", f"{_fmt(s['time_median'], 's')} / {_fmt(s['time_mean'], 's')}"))
        rows.append(("failures (converged=False)", str(s["failures"])))
        errors = [r for r in self.records if r.get("error")]
        if errors:
            first = f"{errors[0]['name']}: {errors[0]['error']}"
            first = first if len(first) <= 120 else first[:117] + "..."
            rows.append(("errors (register raised; scored as failures)",
                         f"{len(errors)} (first: {first})".replace("|", "\\|")))
        width = max(len(r[0]) for r in rows)
        lines = [f"| {'metric'.ljust(width)} | value |", f"|{'-' * (width + 2)}|-------|"]
        lines += [f"| {k.ljust(width)} | {v} |" for k, v in rows]
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------
# Correspondences of a result
# ---------------------------------------------------------------------------------------------------------


def _keypoint_points(result: RegistrationResult) -> dict[str, Any] | None:
    """The first ``keypoint_correspondences`` of the result or of its pipeline steps."""
    if "keypoint_correspondences" in result.info:
        return result.info["keypoint_correspondences"]
    for step in dict(result.info.get("steps", {})).values():
        if isinstance(step, RegistrationResult):
            found = _keypoint_points(step)
            if found is not None:
                return found
    return None


def _coarse_points(result: RegistrationResult) -> dict[str, Any] | None:
    if "coarse_correspondences" in result.info:
        return result.info["coarse_correspondences"]
    for step in dict(result.info.get("steps", {})).values():
        if isinstance(step, RegistrationResult):
            found = _coarse_points(step)
            if found is not None:
                return found
    return None


def _index_correspondences(result: RegistrationResult) -> np.ndarray:
    if len(result.correspondences):
        return np.asarray(result.correspondences)
    for step in dict(result.info.get("steps", {})).values():
        if isinstance(step, RegistrationResult) and len(step.correspondences):
            return np.asarray(step.correspondences)
    return np.zeros((0, 2), dtype=np.int64)


def _correspondences(result: RegistrationResult, source: np.ndarray, target: np.ndarray):
    """(source points (K,3), target points (K,3), confidences (K,)) the result's estimate rests on."""
    kp = _keypoint_points(result)
    if kp is not None:
        p = np.asarray(kp["source"], dtype=np.float64).reshape(-1, 3)
        q = np.asarray(kp["target"], dtype=np.float64).reshape(-1, 3)
        w = kp.get("weights")
        w = np.ones(len(p)) if w is None else np.asarray(w, dtype=np.float64).reshape(-1)
        return p, q, w
    corr = _index_correspondences(result)
    if corr.size and (corr[:, 0].max() >= len(source) or corr[:, 1].max() >= len(target) or corr.min() < 0):
        raise ValueError(
            f"the result's correspondences index outside the input clouds ({len(source)} source, {len(target)} "
            "target points); a Registrator's correspondences must be (source index, target index) into its inputs"
        )
    return source[corr[:, 0]], target[corr[:, 1]], np.ones(len(corr))


# ---------------------------------------------------------------------------------------------------------
# evaluate
# ---------------------------------------------------------------------------------------------------------


def _protocol_key(p: Any) -> str:
    if p.name != "custom":
        return p.name
    parts = []
    if p.rre_threshold is not None:
        parts.append(f"RRE<{p.rre_threshold:g}deg")
    if p.rte_threshold is not None:
        parts.append(f"RTE<{p.rte_threshold:g}")
    if p.rmse_threshold is not None:
        parts.append(f"RMSE<{p.rmse_threshold:g}")
    return ",".join(parts)


def _check_counts(num_correspondences: Any) -> tuple[int | str, ...]:
    if isinstance(num_correspondences, (int, np.integer, str)):
        num_correspondences = (num_correspondences,)
    try:
        counts = tuple(num_correspondences)
    except TypeError:
        raise TypeError(f"num_correspondences must be a list of positive ints (or {ALL_CORRESPONDENCES!r}), "
                        f"got {num_correspondences!r}") from None
    if not counts:
        raise ValueError("num_correspondences must hold at least one count, e.g. (250, 500, 1000, 2500, 5000)")
    out: list[int | str] = []
    for i, n in enumerate(counts):
        if isinstance(n, str):
            if n != ALL_CORRESPONDENCES:
                raise ValueError(f"num_correspondences[{i}] must be a positive int or {ALL_CORRESPONDENCES!r} "
                                 f"(every confident correspondence), got {n!r}")
            out.append(n)
        else:
            out.append(check_scalar(n, f"num_correspondences[{i}]", kind=int, min=1))
    if len(set(out)) != len(out):
        raise ValueError(f"num_correspondences holds a count twice: {list(counts)}")
    return tuple(out)


def _resolve_convention(convention: Any) -> EvaluationConvention | None:
    if convention is None or isinstance(convention, EvaluationConvention):
        return convention
    if not isinstance(convention, str):
        raise TypeError(f"convention must be None, a name of EVALUATION_CONVENTIONS or an EvaluationConvention, "
                        f"got {type(convention).__name__}")
    if convention not in EVALUATION_CONVENTIONS:
        raise ValueError(f"convention must be one of {', '.join(map(repr, EVALUATION_CONVENTIONS))} "
                         f"(see EVALUATION_CONVENTIONS), or None; got {convention!r}")
    return EVALUATION_CONVENTIONS[convention]


def _is_3dlomatch(pairs: Any) -> bool:
    return isinstance(pairs, ThreeDMatchPairs) and pairs.benchmark_name == "3DLoMatch"


def _float_or_none(value: Any) -> float | None:
    return None if value is None else float(value)


def _record_head(i: int, pair: Any, extras: dict) -> dict[str, Any]:
    return {"index": i, "name": str(getattr(pair, "name", "") or f"pair {i}"),
            "scene": extras["scene"] if isinstance(extras.get("scene"), str) else ""}


def _error_record(i: int, pair: Any, extras: dict, exc: Exception, seconds: float, counts) -> dict[str, Any]:
    """The record of a pair whose ``register`` raised: a failure under every protocol, with the error."""
    nan = float("nan")
    return {**_record_head(i, pair, extras), "rre": nan, "rte": nan, "success": {}, "converged": False,
            "time": seconds, "fitness": nan, "num_correspondences": 0,
            "inlier_ratio": {str(n): nan for n in counts}, "num_coarse_correspondences": 0,
            "patch_inlier_ratio": nan, "error": describe_error(exc)}


def _stat(f, values: np.ndarray) -> float:
    return float(f(values)) if values.size else float("nan")


EVALUATION_CONVENTIONS: dict[str, EvaluationConvention] = {
    "cast": EvaluationConvention(
        "cast", "CAST's evaluator (engine/evaluator.py, evaluate_RR.py): FMR = IR > 0.05, CAST's pair list",
        pair_list="cast", fmr_threshold=0.05,
    ),
    "mtpcr": EvaluationConvention(
        "mtpcr", "MT-PCR's evaluator (engine/evaluator.py, evaluate_RR.py): FMR = IR > 0.1, MT-PCR's 7-scene "
        "3DMatch list", pair_list="mtpcr", fmr_threshold=0.1,
    ),
}
"""The evaluation conventions of :func:`evaluate` (``convention=``) and ``pcreg evaluate --convention``.

Both follow their paper's evaluator (``engine/evaluator.py``, run by ``evaluate_RR.py``): non-consecutive
pairs; IR over every correspondence with confidence > 0.1 x the pair's maximum, inlier distance 0.1 m
(``num_correspondences=("all",)``); PMR = PIR > 0.2; RR = RMSE (gt.info form) < 0.2 m, per scene then over
scenes. They differ in:

- ``"cast"``: FMR = IR > 0.05; CAST's pair list (3DMatch: 8 scenes, 1279 pairs).
- ``"mtpcr"``: FMR = IR > 0.1, as MT-PCR's evaluator computes it; MT-PCR's pair list (3DMatch without
  ``7-scenes-redkitchen``: 7 scenes, 830 pairs).

On 3DLoMatch both lists hold the same 1726 non-consecutive pairs.
"""


def evaluate(
    registrator: BaseRegistrator,
    pairs: Iterable[Any],
    *,
    protocol: Any = None,
    rre_threshold: float | None = None,
    rte_threshold: float | None = None,
    inlier_threshold: float | None = None,
    patch_radius: float | None = None,
    num_correspondences: Sequence[int | str] | None = None,
    fmr_threshold: float | None = None,
    convention: str | EvaluationConvention | None = None,
    method: str | None = None,
    pair_voxel_size: bool = True,
    verbose: int = 0,
) -> EvaluationReport:
    """Register every pair, time it, and compute RR, RRE/RTE, IR@n, FMR, PIR/PMR, time and failures.

    Args:
        registrator: a fitted Registrator (any :class:`BaseRegistrator`).
        pairs: pairs with ground truth: :class:`~pcreg.data.RegistrationPair` objects (a dataset) or
            ``(source, target, T_target_source)`` tuples.
        protocol: a name of :data:`pcreg.metrics.PROTOCOLS` (``"kitti"``, ``"3dmatch"``, ...), the group
            ``"eth"``, a :class:`~pcreg.metrics.RecallProtocol`, or None. With None and no thresholds, a pair
            succeeds when RRE < 15° and RTE < 0.3 (input units). ``"3dmatch"`` needs each pair's
            ``extras["info"]`` (:class:`~pcreg.data.ThreeDMatchPairs` provides it); per-scene protocols
            average per ``extras["scene"]`` when every pair has one.
        rre_threshold: degrees; replaces or adds the protocol's rotation condition.
        rte_threshold: input units; replaces or adds the translation condition.
        inlier_threshold: residual (input units) below which a correspondence is an inlier
            (default :data:`DEFAULT_INLIER_THRESHOLD` = 0.1, i.e. 0.1 m for data in metres; scale it with
            your data, e.g. 0.6 m on KITTI).
        patch_radius: distance below which a coarse correspondence counts for PIR (default
            1.5 * ``inlier_threshold``: 0.15 m on 3DMatch).
        num_correspondences: the n of IR@n and FMR@n: positive ints and/or :data:`ALL_CORRESPONDENCES`
            (``"all"``: every correspondence with confidence > 0.1 x the maximum). Default
            :data:`DEFAULT_NUM_CORRESPONDENCES`, or the convention's (``("all",)``).
        fmr_threshold: FMR counts a pair when its IR exceeds this, in (0, 1] (default
            :data:`FMR_THRESHOLD` = 0.05, or the convention's).
        convention: None, a name of :data:`EVALUATION_CONVENTIONS` (``"cast"``, ``"mtpcr"``) or an
            :class:`EvaluationConvention`: a paper's evaluation of 3DMatch / 3DLoMatch. It sets every
            argument above that is left at None (the protocol becomes ``"3dmatch"``, or ``"3dlomatch"`` on
            3DLoMatch pairs) and narrows :class:`~pcreg.data.ThreeDMatchPairs` to its pair list
            (:meth:`EvaluationConvention.select`); other pair sequences are scored as given.
        method: the name shown in the report (default: the Registrator's ``repr``).
        pair_voxel_size: a pair with ``extras["voxel_size"]`` (:class:`~pcreg.data.ScanPairs`,
            :class:`~pcreg.data.SyntheticScenes`, :class:`~pcreg.data.PairFiles` with a voxel) is registered at
            that voxel: every ``voxel_size`` of ``registrator`` and of the Registrators it holds is set to it
            for that pair (:func:`~pcreg.registration.base.using_voxel_size`), as training scales each pair
            by it. False: the Registrator's own ``voxel_size`` for every pair.
        verbose: 0 silent; > 0 a tqdm progress bar.

    Returns:
        An :class:`EvaluationReport`.

    Shape:
        pairs: P pairs of source (N, 3), target (M, 3), T_target_source (4, 4).

    Raises:
        TypeError: ``registrator`` is not a Registrator; a pair of the wrong kind.
        ValueError: no pairs; a pair without ground truth; bad thresholds or counts (named in the message);
            an unknown protocol or convention (the message lists the valid ones); a 3DMatch protocol on
            pairs without ``extras["info"]``; a ThreeDMatchPairs read with another named pair list than
            the convention's.

    Examples:
        >>> import numpy as np
        >>> from pcreg.registration import ICPRegistrator
        >>> pts = np.random.default_rng(0).uniform(-1, 1, (300, 3))
        >>> T = np.eye(4); T[:3, 3] = [0.02, 0.0, 0.01]
        >>> report = evaluate(ICPRegistrator(voxel_size=0.05), [(pts, pts @ T[:3, :3].T + T[:3, 3], T)] * 2,
        ...                   num_correspondences=(100,))
        >>> report.summary["num_pairs"], report.summary["feature_match_recall"]["100"]
        (2, 1.0)
        >>> evaluate(ICPRegistrator(voxel_size=0.05), [(pts, pts, np.eye(4))], protocol="kitti",
        ...          convention="mtpcr").settings["fmr_threshold"]
        0.1
    """
    from ..metrics import pose_error_summary, registration_recall, rotation_error, translation_error
    from ..metrics import feature_match_recall, inlier_ratio, patch_inlier_ratio, patch_matching_recall
    from ..metrics.recall import _resolve

    if not isinstance(registrator, BaseRegistrator):
        raise TypeError(f"registrator must be a pcreg Registrator (BaseRegistrator), got {type(registrator).__name__}")
    conv = _resolve_convention(convention)
    if conv is not None:
        inlier_threshold = conv.inlier_threshold if inlier_threshold is None else inlier_threshold
        num_correspondences = conv.num_correspondences if num_correspondences is None else num_correspondences
        fmr_threshold = conv.fmr_threshold if fmr_threshold is None else fmr_threshold
        min_relative_confidence, pmr_threshold = conv.min_relative_confidence, conv.pmr_threshold
        if protocol is None and rre_threshold is None and rte_threshold is None:
            protocol = "3dlomatch" if _is_3dlomatch(pairs) else conv.protocol
    else:
        min_relative_confidence, pmr_threshold = MIN_RELATIVE_CONFIDENCE, PMR_THRESHOLD
    inlier_threshold = check_scalar(DEFAULT_INLIER_THRESHOLD if inlier_threshold is None else inlier_threshold,
                                    "inlier_threshold", min=0.0, include_min=False)
    patch_radius = check_scalar(_PATCH_RADIUS_FACTOR * inlier_threshold if patch_radius is None else patch_radius,
                                "patch_radius", min=0.0, include_min=False)
    counts = _check_counts(DEFAULT_NUM_CORRESPONDENCES if num_correspondences is None else num_correspondences)
    fmr_threshold = check_scalar(FMR_THRESHOLD if fmr_threshold is None else fmr_threshold, "fmr_threshold",
                                 min=0.0, max=1.0, include_min=False)
    verbose = check_scalar(verbose, "verbose", kind=int, min=0)
    check_bool(pair_voxel_size, "pair_voxel_size")
    if method is not None and not isinstance(method, str):
        raise TypeError(f"method must be a str (a name for the report) or None, got {type(method).__name__}")
    if protocol is None and rre_threshold is None and rte_threshold is None:
        rre_threshold, rte_threshold = DEFAULT_RRE_THRESHOLD, DEFAULT_RTE_THRESHOLD
    protocols, _ = _resolve(protocol, rre_threshold, rte_threshold, None)  # validates early

    if conv is not None:
        pairs = conv.select(pairs)
    selection = ({"benchmark": pairs.benchmark_name or pairs.benchmark, "pair_list": pairs.pair_list, "non_consecutive": pairs.non_consecutive}
                 if isinstance(pairs, ThreeDMatchPairs) else {"benchmark": None, "pair_list": None,
                                                               "non_consecutive": None})
    if not hasattr(pairs, "__len__") or not hasattr(pairs, "__getitem__"):
        pairs = list(pairs)  # datasets stay lazy: one pair in memory at a time
    if len(pairs) == 0:
        raise ValueError("pairs is empty; pass at least one pair with ground truth")
    need_info = any(p.rmse_threshold is not None for p in protocols)
    iterator: Iterable[tuple[int, Any]] = ((i, pairs[i]) for i in range(len(pairs)))
    if verbose:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, total=len(pairs), desc=f"evaluate {type(registrator).__name__}", unit="pair")

    records: list[dict[str, Any]] = []
    T_est, T_gt, infos, scenes = [], [], [], []
    for i, pair in iterator:
        source, target, T = _pair_arrays(pair, i)
        if T is None:
            raise ValueError(f"pairs[{i}] has no ground truth T_target_source; evaluate needs it for every pair")
        T = check_transform(T, f"pairs[{i}].T_target_source")
        src = as_points(source, f"pairs[{i}].source")
        tgt = as_points(target, f"pairs[{i}].target")
        extras = getattr(pair, "extras", {}) or {}
        if need_info and extras.get("info") is None:
            raise ValueError(
                f"protocol {protocol!r} scores pairs by the 3DMatch RMSE, which needs each pair's extras['info'] "
                f"(the gt.info matrix); pairs[{i}] has none: use ThreeDMatchPairs with the benchmark's gt.info "
                "files, or a threshold protocol (e.g. rre_threshold=15, rte_threshold=0.3)"
            )
        voxel = extras.get("voxel_size") if pair_voxel_size else None
        t0 = time.perf_counter()
        try:
            if voxel is None:
                result = registrator.register(src, tgt)
            else:
                with using_voxel_size(registrator, float(voxel)):
                    result = registrator.register(src, tgt)
        except Exception as exc:  # one pair that cannot be registered must not end the evaluation
            records.append({**_error_record(i, pair, extras, exc, time.perf_counter() - t0, counts),
                            "voxel_size": _float_or_none(voxel)})
            T_est.append(np.eye(4))  # scored as a failure through `failed`, whatever it is
            T_gt.append(T)
            infos.append(extras.get("info"))
            scenes.append(records[-1]["scene"])
            continue
        seconds = time.perf_counter() - t0

        p, q, w = _correspondences(result, src, tgt)
        irs = {str(n): (inlier_ratio(p, q, T, threshold=inlier_threshold, scores=w,
                                     top_k=None if n == ALL_CORRESPONDENCES else n,
                                     min_relative_score=min_relative_confidence) if len(p) else float("nan"))
               for n in counts}
        coarse = _coarse_points(result)
        if coarse is not None:
            cs = np.asarray(coarse["source"], dtype=np.float64).reshape(-1, 3)
            ct = np.asarray(coarse["target"], dtype=np.float64).reshape(-1, 3)
            pir, n_coarse = patch_inlier_ratio(cs, ct, T, radius=patch_radius), len(cs)
        else:
            pir, n_coarse = float("nan"), 0
        records.append({
            **_record_head(i, pair, extras),
            "rre": float(rotation_error(result.transformation, T)),
            "rte": float(translation_error(result.transformation, T)),
            "success": {},
            "converged": bool(result.converged),
            "time": seconds,
            "fitness": float(result.fitness),
            "voxel_size": _float_or_none(result.info.get("voxel_size", voxel)),
            "num_correspondences": int(len(p)),
            "inlier_ratio": irs,
            "num_coarse_correspondences": int(n_coarse),
            "patch_inlier_ratio": float(pir),
            "error": None,
        })
        T_est.append(result.transformation)
        T_gt.append(T)
        infos.append(extras.get("info"))
        scenes.append(records[-1]["scene"])

    Te, Tg = np.stack(T_est), np.stack(T_gt)
    failed = np.array([r["error"] is not None for r in records])
    info_arr = None
    if need_info:
        info_arr = np.stack([np.asarray(v, dtype=np.float64) for v in infos])
    summary_protocols: dict[str, Any] = {}
    for proto in protocols:
        scene_arg = scenes if proto.per_scene and all(scenes) else None
        s = pose_error_summary(Te, Tg, proto, infos=info_arr, scenes=scene_arg, failed=failed)
        _, mask = registration_recall(Te, Tg, proto, infos=info_arr, scenes=scene_arg, failed=failed,
                                      return_mask=True)
        key = _protocol_key(proto)
        for rec, ok in zip(records, mask):
            rec["success"][key] = bool(ok)
        summary_protocols[key] = {"recall": s.recall, "rre_mean": s.rre_mean, "rre_median": s.rre_median,
                                  "rte_mean": s.rte_mean, "rte_median": s.rte_median,
                                  "num_successes": s.num_successes}

    rre = np.array([r["rre"] for r in records])[~failed]
    rte = np.array([r["rte"] for r in records])[~failed]
    times = np.array([r["time"] for r in records])
    ir_summary, fmr_summary = {}, {}
    for n in counts:
        v = np.array([r["inlier_ratio"][str(n)] for r in records])
        if np.isnan(v).all():
            ir_summary[str(n)], fmr_summary[str(n)] = float("nan"), float("nan")
        else:
            v = np.nan_to_num(v, nan=0.0)  # a pair without correspondences has IR 0 (a feature-match failure)
            ir_summary[str(n)] = float(v.mean())
            fmr_summary[str(n)] = feature_match_recall(v, fmr_threshold)
    pirs = np.array([r["patch_inlier_ratio"] for r in records])
    has_pir = ~np.isnan(pirs)
    summary = {
        "num_pairs": len(records),
        "protocols": summary_protocols,
        "rre_mean_all": _stat(np.mean, rre),
        "rre_median_all": _stat(np.median, rre),
        "rte_mean_all": _stat(np.mean, rte),
        "rte_median_all": _stat(np.median, rte),
        "inlier_ratio": ir_summary,
        "feature_match_recall": fmr_summary,
        "patch_inlier_ratio": float(pirs[has_pir].mean()) if has_pir.any() else float("nan"),
        "patch_matching_recall": (patch_matching_recall(pirs[has_pir], pmr_threshold) if has_pir.any()
                                  else float("nan")),
        "time_median": _stat(np.median, times),
        "time_mean": _stat(np.mean, times),
        "failures": int(sum(not r["converged"] for r in records)),
        "errors": int(failed.sum()),
    }
    settings = {
        "convention": None if conv is None else conv.name,
        "convention_description": None if conv is None else conv.description,
        **selection,
        "protocols": list(summary_protocols),
        "inlier_threshold": float(inlier_threshold),
        "patch_radius": float(patch_radius),
        "num_correspondences": list(counts),
        "min_relative_confidence": float(min_relative_confidence),
        "fmr_threshold": float(fmr_threshold),
        "pmr_threshold": float(pmr_threshold),
    }
    if method is None:
        method = " ".join(repr(registrator).split())  # one line
    return EvaluationReport(method, tuple(records), summary, settings)
