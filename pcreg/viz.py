"""Headless pictures of registrations and serializations, written as PNG files.

Everything draws with matplotlib's object-oriented API (``Figure`` + the Agg canvas): no display, no
pyplot state, no backend switch, safe in tests, on servers and in worker processes. matplotlib is imported
when a function is called, not when this module is.

Clouds are drawn as 2-D projections on the principal axes of the target (from its PCA), with equal
aspect: a *top* view along the target's thinnest axis (the bird's-eye view of a LiDAR scan, the widest
silhouette of an object) and a *side* view along its middle axis (where a tilt or a vertical offset shows).
The view direction is oriented towards +z, so a LiDAR scan is seen from above, and the frame is
right-handed, so pictures are never mirrored.

Examples:
    >>> import tempfile
    >>> from pcreg.data import load_lidar_pair
    >>> from pcreg.viz import render_registration
    >>> pair = load_lidar_pair()
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     png = render_registration(pair.source, pair.target, pair.T_target_source, f"{tmp}/pair.png",
    ...                               max_points=2000, dpi=40)
    ...     png.read_bytes()[:8]
    b'\\x89PNG\\r\\n\\x1a\\n'
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence, Union

import numpy as np

from ._array import to_numpy
from .io import _as_path, _atomic_write
from .validation import check_points, check_random_state, check_scalar, check_transform

__all__ = ["SOURCE_COLOR", "TARGET_COLOR", "render_registration", "render_serialization"]

PathLike = Union[str, os.PathLike]

SOURCE_COLOR = "#ff7f0e"
"""Colour of the source cloud in every picture (matplotlib's orange)."""
TARGET_COLOR = "#1f77b4"
"""Colour of the target cloud in every picture (matplotlib's blue)."""

_PANEL_WIDTH = 5.5  # inches


def _figure_api():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("pcreg.viz needs matplotlib; install it with: pip install matplotlib") from None
    return Figure, FigureCanvasAgg


def _png_path(path: Any) -> Path:
    p = _as_path(path)
    if p.suffix.lower() != ".png":
        raise ValueError(f"path must end in .png (pcreg.viz writes PNG images), got {str(p)!r}")
    return p


def _points(x: Any, name: str) -> np.ndarray:
    arr, _ = to_numpy(x)
    return check_points(arr, name)


def _subsample(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def _view_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and a right-handed frame (rows e1, e2, e3) from the PCA of ``points``.

    e1 is the widest principal axis, e3 the thinnest (the viewing direction of the top view, turned
    towards +z), e2 = e3 x e1.
    """
    sample = points[:: max(1, len(points) // 50000)]
    center = sample.mean(axis=0)
    if len(sample) < 3:
        return center, np.eye(3)
    _, vecs = np.linalg.eigh(np.cov((sample - center).T))  # ascending eigenvalues
    e1, e3 = vecs[:, 2], vecs[:, 0]
    e1 = e1 if e1[np.argmax(np.abs(e1))] > 0 else -e1
    if abs(e3[2]) > 1e-6:
        e3 = e3 if e3[2] > 0 else -e3
    elif e3[np.argmax(np.abs(e3))] < 0:
        e3 = -e3
    return center, np.stack([e1, np.cross(e3, e1), e3])


def _extent(uv: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(uv, [1, 99], axis=0)
    return np.maximum(hi - lo, 1e-12)


def _style_axes(ax, xlabel: str, ylabel: str) -> None:
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, linewidth=0.3, alpha=0.5)


def render_registration(
    source: Any,
    target: Any,
    T: Any,
    path: PathLike,
    *,
    T_init: Any = None,
    title: str | None = None,
    max_points: int = 20000,
    random_state: Any = 0,
    dpi: int = 100,
) -> Path:
    """Draw a pair before and after alignment, side by side, and write it to a PNG file (atomically).

    The left column shows the source as given (or moved by ``T_init``), the right column the source moved
    by ``T``; the target (blue) is the same in both, the source is orange. The top row looks along the
    target's thinnest principal axis (top-down for a LiDAR scan), the bottom row along its middle axis
    (side view). Each cloud is subsampled deterministically to ``max_points`` (the same source points in
    both columns).

    Args:
        source: the source cloud (numpy array or torch tensor).
        target: the target cloud.
        T: the estimated ``T_target_source``, rigid.
        path: destination ``.png`` file; missing folders are created.
        T_init: optional initial transform for the *before* column (e.g. the initial guess of ICP).
        title: optional figure title.
        max_points: most points drawn per cloud (>= 1).
        random_state: seed or ``numpy.random.Generator`` of the subsampling.
        dpi: resolution; the image is about ``11 * dpi`` pixels wide.

    Returns:
        ``path`` as a ``pathlib.Path``.

    Shape:
        - source: (N, 3)
        - target: (M, 3)
        - T, T_init: (4, 4)

    Raises:
        TypeError: non-numeric clouds, a path that is not a str or path, a non-integer ``max_points``.
        ValueError: clouds not (N, 3), empty or with NaN; ``T``/``T_init`` not rigid; ``path`` not a
            ``.png``; ``max_points`` < 1; ``dpi`` out of [10, 1000].
        ImportError: matplotlib is missing.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> from pcreg.geometry import random_transform
        >>> from pcreg.viz import render_registration
        >>> target = np.random.default_rng(0).normal(size=(500, 3)) * [5.0, 3.0, 0.5]
        >>> T = random_transform(1, max_angle=20.0)
        >>> source = (target - T[:3, 3]) @ T[:3, :3]  # so that target = source @ R.T + t
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     png = render_registration(source, target, T, f"{tmp}/check.png", title="toy", dpi=40)
        ...     png.name, png.stat().st_size > 1000
        ('check.png', True)
    """
    source = _points(source, "source")
    target = _points(target, "target")
    T = check_transform(to_numpy(T)[0], "T")
    T_init = None if T_init is None else check_transform(to_numpy(T_init)[0], "T_init")
    p = _png_path(path)
    max_points = check_scalar(max_points, "max_points", kind=int, min=1)
    dpi = check_scalar(dpi, "dpi", kind=float, min=10, max=1000)
    if title is not None and not isinstance(title, str):
        raise TypeError(f"title must be a str or None, got {type(title).__name__}")
    rng = check_random_state(random_state)
    Figure, FigureCanvasAgg = _figure_api()

    src = source[_subsample(len(source), max_points, rng)]
    tgt = target[_subsample(len(target), max_points, rng)]
    before = src if T_init is None else _apply(T_init, src)
    after = _apply(T, src)
    center, frame = _view_frame(target)
    views = [((0, 1), "top view (along the thinnest axis)"), ((0, 2), "side view (along the middle axis)")]
    proj = {k: (v - center) @ frame.T for k, v in (("target", tgt), ("before", before), ("after", after))}
    ext = _extent(proj["target"])
    ratios = [float(np.clip(ext[j] / ext[i], 0.25, 1.5)) for (i, j), _ in views]

    fig = Figure(figsize=(2 * _PANEL_WIDTH, _PANEL_WIDTH * sum(ratios) + 1.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, gridspec_kw={"height_ratios": ratios}, squeeze=False)
    size = float(np.clip(6000.0 / max(len(src), len(tgt)), 0.3, 6.0))
    columns = [("before" + (" (as given)" if T_init is None else " (under T_init)"), "before"),
               ("after (under T)", "after")]
    for col, (heading, key) in enumerate(columns):
        for row, ((i, j), view) in enumerate(views):
            ax = axes[row, col]
            t, s = proj["target"], proj[key]
            ax.scatter(t[:, i], t[:, j], s=size, c=TARGET_COLOR, linewidths=0, alpha=0.6, rasterized=True)
            ax.scatter(s[:, i], s[:, j], s=size, c=SOURCE_COLOR, linewidths=0, alpha=0.6, rasterized=True)
            _style_axes(ax, f"target PC{i + 1}", f"target PC{j + 1}")
            ax.set_title(f"{heading}: {view}", fontsize=9)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="", marker="o", color=c, label=f"{name} ({n} points drawn)")
               for c, name, n in ((SOURCE_COLOR, "source", len(src)), (TARGET_COLOR, "target", len(tgt)))]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=9, frameon=False)
    if title:
        fig.suptitle(title)
    return _atomic_write(p, lambda fh: fig.savefig(fh, format="png", dpi=dpi))


def render_serialization(
    points: Any,
    path: PathLike,
    *,
    orders: str | Sequence[str] = ("z", "hilbert"),
    grid_size: float | None = None,
    depth: int | None = None,
    max_points: int = 3000,
    random_state: Any = 0,
    title: str | None = None,
    dpi: int = 100,
) -> Path:
    """Draw the path of space-filling curves through a cloud, one panel per order, as a PNG (atomically).

    The points are serialized with :func:`pcreg.serialization.serialize` and joined in curve order by a
    line coloured from start (dark) to end (yellow); each panel's title gives the curve's locality, the
    mean 3-D distance between consecutive points. The view is the top view of :func:`render_registration`.
    Crop or voxelize a large scan first so the path stays readable (a few thousand points).

    Args:
        points: the cloud (numpy array or torch tensor).
        path: destination ``.png`` file; missing folders are created.
        orders: one order name or several (see :data:`pcreg.serialization.ORDERS`), e.g. ``("z", "hilbert")``.
        grid_size: cell side of the serialization grid in point units; None fits the cloud into
            ``2**depth`` cells per axis.
        depth: curve depth; None means 16 without a ``grid_size`` and the smallest sufficient depth with one.
        max_points: the cloud is subsampled deterministically to this many points first (>= 2).
        random_state: seed or ``numpy.random.Generator`` of the subsampling.
        title: optional figure title.
        dpi: resolution.

    Returns:
        ``path`` as a ``pathlib.Path``.

    Shape:
        points: (N, 3), N >= 2

    Raises:
        TypeError, ValueError: bad points, path, ``max_points`` or ``dpi``; unknown orders, or a grid out
            of range (from :func:`pcreg.serialization.serialize`).
        ImportError: matplotlib is missing.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> from pcreg.viz import render_serialization
        >>> pts = np.random.default_rng(0).random((400, 3)) * [10.0, 10.0, 1.0]
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     png = render_serialization(pts, f"{tmp}/curves.png", orders=("z", "hilbert"), dpi=40)
        ...     png.stat().st_size > 1000
        True
    """
    points = check_points(to_numpy(points)[0], "points", min_points=2)
    p = _png_path(path)
    max_points = check_scalar(max_points, "max_points", kind=int, min=2)
    dpi = check_scalar(dpi, "dpi", kind=float, min=10, max=1000)
    if title is not None and not isinstance(title, str):
        raise TypeError(f"title must be a str or None, got {type(title).__name__}")
    names = (orders,) if isinstance(orders, str) else tuple(orders)
    if depth is None and grid_size is None:
        depth = 16
    rng = check_random_state(random_state)
    from .serialization import serialize

    pts = points[_subsample(len(points), max_points, rng)]
    s = serialize(pts, order=list(names), grid_size=grid_size, depth=depth)
    Figure, FigureCanvasAgg = _figure_api()
    from matplotlib.collections import LineCollection

    center, frame = _view_frame(pts)
    uv = ((pts - center) @ frame.T)[:, :2]
    ext = _extent(uv)
    ratio = float(np.clip(ext[1] / ext[0], 0.25, 1.5))
    k = len(s.orders)
    fig = Figure(figsize=(k * _PANEL_WIDTH + 1.0, _PANEL_WIDTH * ratio + 0.9), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, k, squeeze=False)[0]
    position = np.linspace(0.0, 1.0, max(len(pts) - 1, 1))
    lines = None
    for ax, name, perm in zip(axes, s.orders, np.asarray(s.order)):
        path_uv = uv[perm]
        step = np.linalg.norm(np.diff(pts[perm], axis=0), axis=1)
        segments = np.stack([path_uv[:-1], path_uv[1:]], axis=1)
        lines = LineCollection(segments, array=position, cmap="viridis", linewidths=0.8)
        ax.add_collection(lines)
        ax.scatter(uv[:, 0], uv[:, 1], s=2.0, c="0.4", linewidths=0, zorder=3)
        ax.autoscale_view()
        _style_axes(ax, "PC1", "PC2")
        ax.set_title(f"{name}: mean step {step.mean():.3g} ({len(pts)} points)", fontsize=9)
    cbar = fig.colorbar(lines, ax=list(axes), shrink=0.8)
    cbar.set_label("position along the curve", fontsize=8)
    cbar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title)
    return _atomic_write(p, lambda fh: fig.savefig(fh, format="png", dpi=dpi))
