"""Pose metrics: snippet ATE (the anchors' and the true RMSE), full-trajectory ATE after Sim(3), RPE."""

from __future__ import annotations

import numpy as np

from geometry.trajectory import absolute_trajectory_error, path_length, relative_pose_error, snippet_ate

__all__ = ["pose_metrics"]


def pose_metrics(pred: np.ndarray, gt: np.ndarray, snippet_length: int = 5) -> dict:
    """Snippet ATE (theirs and RMSE), full ATE after Sim(3) (with ``relative`` = RMSE / path length) and RPE."""
    snip = snippet_ate(pred, gt, snippet_length)
    snip.pop("per_snippet")
    ate = absolute_trajectory_error(pred, gt, "sim3")
    ate.pop("errors")
    length = path_length(gt)
    ate["relative"] = ate["rmse"] / length if length > 0 else None
    return {"snippet": snip, "ate_full": ate, "rpe": relative_pose_error(pred, gt, 1), "path_length": length}
