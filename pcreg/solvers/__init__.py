"""Rigid solvers: weighted Kabsch (SVD), RANSAC on correspondences, and ICP.

- :func:`kabsch`: closed-form weighted least squares between paired points (numpy or differentiable torch).
- :func:`ransac`: robust estimation from putative (source index, target index) pairs; numba, seeded,
  independent of the thread count.
- :func:`local_hypotheses`: candidate poses from local groups of weighted correspondences, ranked by
  weighted inlier count (local-to-global registration).
- :func:`icp`: local refinement of an initial pose, point-to-point or point-to-plane.

All return ``T_target_source`` transforms with ``target ≈ source @ R.T + t``.
"""

from __future__ import annotations

from ._hypotheses import PoseHypotheses, local_hypotheses
from ._icp import IcpResult, icp
from ._kabsch import kabsch
from ._ransac import RansacResult, ransac

__all__ = ["kabsch", "ransac", "RansacResult", "local_hypotheses", "PoseHypotheses", "icp", "IcpResult"]
