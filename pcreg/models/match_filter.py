"""A learned inlier filter for descriptor matches: CAST's compatibility-graph filter on rigid-invariant inputs.

Putative matches between two clouds' descriptors (FPFH, say) are mostly wrong when the clouds overlap little;
RANSAC then needs many draws to hit three right ones. :class:`MatchFilter` scores each match with
:class:`~pcreg.nn.compatibility.CompatibilityGraphFilter` (``centering="none"``), which sees the matches only
through quantities that no rigid motion of either cloud changes, so it can transfer across sensors:

- :func:`match_candidates`: each source point's nearest target descriptor and each target point's nearest
  source descriptor (the union), the ``max_candidates`` best by ratio test, with five inputs per match: the
  ratio of the descriptor distance to the second-nearest one from each side (capped at 2), the mutual flag,
  the descriptor distance over the set's median, and 10 x the fraction of matches whose pairwise lengths agree
  with it within ``sigma`` voxels;
- :class:`MatchFilter`: inlier logits from those inputs and the matched points in voxel units (the filter's
  compatibility ``beta`` uses the same ``sigma``);
- :func:`label_candidates` marks the true ones under a known pose; :func:`fit_match_filter`: class-balanced binary cross-entropy on labelled candidate sets;
- :meth:`MatchFilter.save` / :meth:`MatchFilter.load` (``config.json`` + ``weights.pt``; a shipped name of
  :data:`PRETRAINED_FILTERS` loads from the package).

``FPFHRansacRegistrator(match_filter="fpfh-filter")`` runs RANSAC on the matches this filter keeps.

Examples:
    >>> import numpy as np, torch
    >>> from pcreg.models.match_filter import MatchFilter, match_candidates
    >>> rng = np.random.default_rng(0)
    >>> pts = rng.random((200, 3))
    >>> feats = rng.random((200, 8))
    >>> cand = match_candidates(pts, pts, feats, feats, voxel_size=0.05)
    >>> cand.pairs.shape[1], cand.inputs.shape[1]
    (2, 5)
    >>> MatchFilter(random_state=0).probabilities(cand, pts, pts, 0.05).shape == (len(cand.pairs),)
    True
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import torch
from torch import nn

from ..nn.compatibility import CompatibilityGraphFilter
from ..validation import check_random_state, check_scalar

__all__ = ["INPUTS", "PRETRAINED_FILTERS", "LabelledCandidates", "MatchCandidates", "MatchFilter",
           "fit_match_filter", "label_candidates", "match_candidates"]

INPUTS = ("source-side ratio", "target-side ratio", "mutual flag", "distance / median", "10 x compatible fraction")
"""The per-match inputs of :func:`match_candidates`, in column order."""
PRETRAINED_FILTERS = {"fpfh-filter": "fpfh-filter"}
"""Shipped filters (folders of ``pcreg/weights``): ``"fpfh-filter"``, trained on the FPFH matches (defaults
of :class:`~pcreg.registration.FPFHRansacRegistrator`) of pairs cut from the training scans."""
_CONFIG, _WEIGHTS = "config.json", "weights.pt"


class MatchCandidates(NamedTuple):
    """Candidate matches: ``pairs`` (K, 2) int64 (source index, target index), ``inputs`` (K, 5) float64."""

    pairs: np.ndarray
    inputs: np.ndarray


def _lengths_agree(target_points: np.ndarray, source_points: np.ndarray, sigma: float) -> np.ndarray:
    """(K,) fraction of the matches j with | ||p_i - p_j|| - ||x_i - x_j|| | < sigma (i itself included)."""
    p = torch.as_tensor(target_points, dtype=torch.float32)
    x = torch.as_tensor(source_points, dtype=torch.float32)
    diff = torch.cdist(p, p) - torch.cdist(x, x)
    return (diff.abs() < sigma).to(torch.float64).mean(dim=1).numpy()


def match_candidates(source: np.ndarray, target: np.ndarray, features_source: np.ndarray,
                     features_target: np.ndarray, voxel_size: float, *, max_candidates: int = 1000,
                     sigma: float = 1.5) -> MatchCandidates:
    """Candidate matches in both directions of feature space and their rigid-invariant inputs.

    Args:
        source: the source points the descriptors describe.
        target: the target points.
        features_source: the source descriptors.
        features_target: the target descriptors (the same width).
        voxel_size: the clouds' spacing; lengths are compared in voxels.
        max_candidates: keep the best this many by the smaller of the two ratios (the filter is quadratic in K).
        sigma: length agreement of the compatible fraction, in voxels.

    Returns:
        :class:`MatchCandidates`, ordered by ratio (best first; ties in index order).

    Shape:
        - source: (N, 3), features_source: (N, C); target: (M, 3), features_target: (M, C)
        - pairs: (K, 2), inputs: (K, 5), K <= min(N + M, max_candidates)
    """
    from scipy.spatial import cKDTree

    voxel_size = check_scalar(voxel_size, "voxel_size", min=0.0, include_min=False)
    max_candidates = check_scalar(max_candidates, "max_candidates", kind=int, min=1)
    fs, ft = np.asarray(features_source, np.float64), np.asarray(features_target, np.float64)
    if len(fs) < 2 or len(ft) < 2:
        raise ValueError(f"match_candidates needs at least 2 descriptors on each side, got {len(fs)} and {len(ft)}")
    ds, js = cKDTree(ft, balanced_tree=False).query(fs, k=2)
    dt, it = cKDTree(fs, balanced_tree=False).query(ft, k=2)
    forward = np.stack([np.arange(len(fs)), js[:, 0]], axis=1)
    backward = np.stack([it[:, 0], np.arange(len(ft))], axis=1)
    pairs = np.unique(np.concatenate([forward, backward]), axis=0)
    d = np.linalg.norm(fs[pairs[:, 0]] - ft[pairs[:, 1]], axis=1)
    tiny = 1e-12
    ratio_s = d / (ds[pairs[:, 0], 1] + tiny)  # < 1 when this target is the source point's nearest
    ratio_t = d / (dt[pairs[:, 1], 1] + tiny)
    best = np.argsort(np.minimum(ratio_s, ratio_t), kind="stable")[:max_candidates]
    pairs, d, ratio_s, ratio_t = pairs[best], d[best], ratio_s[best], ratio_t[best]
    mutual = (js[pairs[:, 0], 0] == pairs[:, 1]) & (it[pairs[:, 1], 0] == pairs[:, 0])
    agree = _lengths_agree(np.asarray(target)[pairs[:, 1]] / voxel_size, np.asarray(source)[pairs[:, 0]] / voxel_size,
                           sigma)
    inputs = np.stack([np.minimum(ratio_s, 2.0), np.minimum(ratio_t, 2.0), mutual.astype(np.float64),
                       d / (np.median(d) + tiny), 10.0 * agree], axis=1)
    return MatchCandidates(pairs.astype(np.int64), inputs)


class MatchFilter(nn.Module):
    """Inlier logits of candidate matches (:class:`~pcreg.nn.compatibility.CompatibilityGraphFilter` on
    :data:`INPUTS`, ``centering="none"``, lengths in voxels).

    Args:
        hidden_dim: filter width.
        num_layers: unary + attention layers.
        sigma: compatibility length scale, in voxels (also the candidates' ``sigma``).
        group_norm: GroupNorm groups (dividing ``hidden_dim``).
        random_state: seed of the initial weights (None: torch's global generator).

    Shape:
        - inputs: (K, 5); target_points, source_points: (K, 3) in voxel units -> (K,) logits
    """

    def __init__(self, hidden_dim: int = 32, num_layers: int = 3, sigma: float = 1.5, group_norm: int = 4, *,
                 random_state: int | None = None) -> None:
        super().__init__()
        self.config = {"hidden_dim": hidden_dim, "num_layers": num_layers, "sigma": sigma, "group_norm": group_norm}
        with torch.random.fork_rng(devices=[], enabled=random_state is not None):
            if random_state is not None:
                torch.manual_seed(int(random_state))
            self.filter = CompatibilityGraphFilter(len(INPUTS), hidden_dim, num_layers=num_layers, sigma=sigma,
                                                   centering="none", group_norm=group_norm)

    @property
    def sigma(self) -> float:
        return float(self.config["sigma"])

    def forward(self, inputs: torch.Tensor, target_points: torch.Tensor, source_points: torch.Tensor) -> torch.Tensor:
        """Inlier logits (K,) of the matches ``(target_points[i], source_points[i])``, in voxel units."""
        return self.filter(inputs, target_points, source_points)

    def _tensors(self, candidates: MatchCandidates, source: np.ndarray, target: np.ndarray, voxel_size: float):
        f32 = torch.float32
        pairs = candidates.pairs
        return (torch.as_tensor(candidates.inputs, dtype=f32),
                torch.as_tensor(np.asarray(target)[pairs[:, 1]] / voxel_size, dtype=f32),
                torch.as_tensor(np.asarray(source)[pairs[:, 0]] / voxel_size, dtype=f32))

    @torch.no_grad()
    def probabilities(self, candidates: MatchCandidates, source: np.ndarray, target: np.ndarray,
                      voxel_size: float) -> np.ndarray:
        """(K,) float64 inlier probabilities of ``candidates`` (from :func:`match_candidates` on these clouds)."""
        if len(candidates.pairs) == 0:
            return np.zeros(0)
        was = self.training
        self.eval()
        try:
            logits = self(*self._tensors(candidates, source, target, voxel_size))
        finally:
            self.train(was)
        return torch.sigmoid(logits).double().numpy()

    def save(self, folder: str | Path, *, extra: dict | None = None) -> Path:
        """Write ``config.json`` (with ``extra``, e.g. how it was trained) and ``weights.pt`` into ``folder``."""
        from ..io import _atomic_write

        folder = Path(folder)
        text = json.dumps({"model": "MatchFilter", "config": self.config, **(extra or {})}, indent=1) + "\n"
        _atomic_write(folder / _WEIGHTS, lambda fh: torch.save(self.state_dict(), fh), "folder")
        _atomic_write(folder / _CONFIG, lambda fh: fh.write(text.encode()), "folder")
        return folder

    @staticmethod
    def weights_file(name_or_folder: str | Path) -> Path:
        """The ``weights.pt`` of a :data:`PRETRAINED_FILTERS` name or of a folder written by :meth:`save`.

        Raises:
            FileNotFoundError: neither a shipped name nor a folder with ``config.json`` and ``weights.pt``.
        """
        if isinstance(name_or_folder, str) and name_or_folder in PRETRAINED_FILTERS:
            folder = Path(__file__).resolve().parents[1] / "weights" / PRETRAINED_FILTERS[name_or_folder]
        else:
            folder = Path(name_or_folder)
        if not (folder / _CONFIG).is_file() or not (folder / _WEIGHTS).is_file():
            raise FileNotFoundError(
                f"match filter {str(name_or_folder)!r} is neither a shipped name ({sorted(PRETRAINED_FILTERS)}) nor "
                f"a folder with {_CONFIG} and {_WEIGHTS} (written by MatchFilter.save)")
        return folder / _WEIGHTS

    @classmethod
    def load(cls, name_or_folder: str | Path) -> MatchFilter:
        """A filter from a :data:`PRETRAINED_FILTERS` name or a folder written by :meth:`save`, in eval mode."""
        folder = cls.weights_file(name_or_folder).parent
        meta = json.loads((folder / _CONFIG).read_text())
        model = cls(**meta["config"])
        model.load_state_dict(torch.load(folder / _WEIGHTS, map_location="cpu", weights_only=True))
        return model.eval()


class LabelledCandidates(NamedTuple):
    """One training sample: candidates on two clouds at ``voxel_size``, ``labels`` (K,) bool (true matches)."""

    candidates: MatchCandidates
    source: np.ndarray
    target: np.ndarray
    voxel_size: float
    labels: np.ndarray


def label_candidates(candidates: MatchCandidates, source: np.ndarray, target: np.ndarray, voxel_size: float,
                     T_target_source: np.ndarray, *, inlier_voxels: float = 1.5) -> LabelledCandidates:
    """``candidates`` labelled true where the true pose maps the source point within ``inlier_voxels`` voxels of
    its target point (1.5: independent samplings put true matches up to about a voxel apart)."""
    T = np.asarray(T_target_source, np.float64)
    src, tgt = np.asarray(source, np.float64), np.asarray(target, np.float64)
    pairs = candidates.pairs
    residual = np.linalg.norm(src[pairs[:, 0]] @ T[:3, :3].T + T[:3, 3] - tgt[pairs[:, 1]], axis=1)
    return LabelledCandidates(candidates, src, tgt, float(voxel_size), residual < inlier_voxels * voxel_size)


def fit_match_filter(samples: Sequence[LabelledCandidates], *, epochs: int = 8, lr: float = 1e-3,
                     random_state: int = 0, log: Callable[[str], Any] | None = print, **filter_args) -> MatchFilter:
    """A :class:`MatchFilter` fitted on ``samples`` by class-balanced binary cross-entropy (each sample's true
    and false matches weigh one half each), Adam at ``lr`` halved every third epoch, one sample per step in an
    order drawn from ``random_state``; samples with no true match or fewer than 8 candidates are skipped."""
    epochs = check_scalar(epochs, "epochs", kind=int, min=1)
    rng = check_random_state(random_state)
    model = MatchFilter(random_state=int(rng.integers(2**31)), **filter_args)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, 3, 0.5)
    usable = [s for s in samples if s.labels.any() and len(s.labels) >= 8]
    if not usable:
        raise ValueError("fit_match_filter: no sample has a true match among at least 8 candidates")
    model.train()
    for epoch in range(epochs):
        total, t0 = 0.0, time.perf_counter()
        for k in rng.permutation(len(usable)):
            s = usable[k]
            y = torch.as_tensor(s.labels, dtype=torch.float32)
            pos = float(y.sum())
            weight = torch.where(y > 0, 0.5 / pos, 0.5 / max(len(y) - pos, 1.0))
            logits = model(*model._tensors(s.candidates, s.source, s.target, s.voxel_size))
            loss = nn.functional.binary_cross_entropy_with_logits(logits, y, weight=weight, reduction="sum")
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
        sched.step()
        if log is not None:
            log(f"epoch {epoch + 1}/{epochs}: loss {total / len(usable):.4f} ({time.perf_counter() - t0:.0f} s, "
                f"{len(usable)} samples)")
    return model.eval()
