"""Projection and back-projection between the camera frame (mm) and pixels."""

from __future__ import annotations

import numpy as np


def transform_points(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``R @ x + t`` for points (N, 3)."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (N, 3), mm, to pixels (N, 2).

    Pixel ``(i, j)`` spans ``[i, i+1) x [j, j+1)``, so a point lands in pixel ``floor(uv)``. Points
    at or behind z = 0 give inf/nan;
    callers that may see them check ``points_cam[:, 2] > 0`` first."""
    p = np.asarray(points_cam, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = p[:, 0] / p[:, 2]
        y = p[:, 1] / p[:, 2]
    return np.column_stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]])


def projected_box(pose, K: np.ndarray, points: np.ndarray) -> list[float] | None:
    """BOP box ``[x, y, w, h]`` (px) of model ``points`` (N, 3) projected at ``pose`` (a
    :class:`~finepose.geometry.pose.Pose`); None when any lies behind the camera."""
    p = pose.apply(points)
    if (p[:, 2] <= 1.0).any():
        return None
    uv = project_points(p, K)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return [float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])]


def backproject(uv: np.ndarray, depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) with depths z (N,) in mm -> camera-frame points (N, 3)."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth_mm, dtype=np.float64).reshape(-1)
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.column_stack([x * z, y * z, z])


def depth_to_distance(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth image (H, W), z in mm, -> distance from the camera centre along each pixel's ray."""
    h, w = depth_mm.shape
    u = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    scale = np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)
    return depth_mm * scale


def pixel_centers(ij: np.ndarray) -> np.ndarray:
    """Integer pixel indices (N, 2) as (column, row) -> image coordinates of their centres."""
    return np.asarray(ij, dtype=np.float64) + 0.5
