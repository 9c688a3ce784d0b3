"""Registration metrics: pose errors, RMSE, registration recall per benchmark protocol, correspondence metrics,
and the fitness / inlier RMSE of an estimate.

Every metric takes numpy arrays or torch tensors (any device and float dtype) and computes in float64 on the
host. Results are Python ``float`` for one pair and float64 numpy arrays of shape (B,) for a batch, whatever
the input kind: metrics are reported numbers, not differentiable quantities (use the losses for training).

- Pose errors: `rotation_error` (RRE, degrees), `translation_error` (RTE), `rmse` (over
  source points) and `rmse_3dmatch` (the 3DMatch benchmark's gt.info covariance form).
- Recall: `registration_recall` and `pose_error_summary` under the protocols in
  `PROTOCOLS` (3DMatch, 3DLoMatch, KITTI, the three ETH levels) or custom thresholds.
- Correspondences: `inlier_ratio` (with CAST's IR@n selection), `feature_match_recall`,
  `patch_inlier_ratio`, `patch_matching_recall`.
- Alignment without ground truth: `evaluate_registration` (fitness, inlier RMSE and nearest-neighbour pairs
  under an estimate, as a `RegistrationResult` reports them).
- 3DMatch benchmark files: `read_gt_log`, `read_gt_info`.

Examples:
    >>> import numpy as np
    >>> from pcreg.metrics import rotation_error, translation_error
    >>> T = np.eye(4); T[:3, 3] = [0.0, 0.0, 1.0]
    >>> rotation_error(T, np.eye(4)), translation_error(T, np.eye(4))
    (0.0, 1.0)
"""

from __future__ import annotations

from .correspondence import feature_match_recall, inlier_ratio, patch_inlier_ratio, patch_matching_recall
from .fitness import evaluate_registration
from .pose import rmse, rmse_3dmatch, rotation_error, translation_error
from .recall import (
    PROTOCOL_GROUPS,
    PROTOCOLS,
    PoseErrorSummary,
    RecallProtocol,
    pose_error_summary,
    registration_recall,
)
from .threedmatch import read_gt_info, read_gt_log

__all__ = [
    "rotation_error",
    "translation_error",
    "rmse",
    "rmse_3dmatch",
    "RecallProtocol",
    "PROTOCOLS",
    "PROTOCOL_GROUPS",
    "PoseErrorSummary",
    "registration_recall",
    "pose_error_summary",
    "inlier_ratio",
    "feature_match_recall",
    "patch_inlier_ratio",
    "patch_matching_recall",
    "evaluate_registration",
    "read_gt_log",
    "read_gt_info",
]
