"""Pose error metrics (SPEC section 7): BOP's definitions (MSSD, MSPD, VSD, ADD, ADD-S), their
BOP'19 average recalls, and the thesis's own (RE, RMSE, viewpoint MPE, azimuth/elevation errors).

Distances are mm, image errors px, angles degrees. Symmetries are passed as ``(Rs, ts)`` from
:meth:`finepose.models.ObjectModel.symmetry_transforms` (identity included).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from finepose.geometry.pose import Pose
from finepose.geometry.projection import depth_to_distance, project_points
from finepose.geometry.viewpoint import pose_to_viewpoint

# BOP'19 thresholds (bop_toolkit's eval_bop19_pose.py).
MSSD_THRESHOLDS_FRAC = np.arange(0.05, 0.51, 0.05)   # x diameter
MSPD_THRESHOLDS_PX = np.arange(5, 51, 5).astype(float)  # x image width / 640
VSD_TAUS_FRAC = np.arange(0.05, 0.51, 0.05)          # x diameter (misalignment tolerance)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)          # error thresholds
VSD_DELTA_MM = 15.0
VISIB_MIN = 0.1


def _identity_syms() -> tuple[np.ndarray, np.ndarray]:
    return np.eye(3)[None], np.zeros((1, 3))


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two BOP boxes ``[x, y, w, h]``."""
    iw = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else float(list(a) == list(b))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of ``R_est R_gt^T`` in degrees (0..180)."""
    c = (np.trace(np.asarray(R_est) @ np.asarray(R_gt).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def symmetric_rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray, sym_Rs: np.ndarray | None = None) -> float:
    """Smallest rotation error over the ground truth's symmetric equivalents ``R_gt @ S``."""
    if sym_Rs is None:
        return rotation_error_deg(R_est, R_gt)
    M = np.einsum("ij,sjk->sik", np.asarray(R_gt), sym_Rs)  # R_gt S
    c = (np.einsum("ij,sij->s", np.asarray(R_est), M) - 1.0) / 2.0  # trace(R_est M^T)
    return float(np.degrees(np.arccos(np.clip(c.max(), -1.0, 1.0))))


def translation_error_mm(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(t_est, float).reshape(3) - np.asarray(t_gt, float).reshape(3)))


def add(pose_est: Pose, pose_gt: Pose, points: np.ndarray) -> float:
    """ADD: mean distance (mm) between model points under the two poses."""
    return float(np.linalg.norm(pose_est.apply(points) - pose_gt.apply(points), axis=1).mean())


def adds(pose_est: Pose, pose_gt: Pose, points: np.ndarray, reference_points: np.ndarray | None = None) -> float:
    """ADD-S (ADI): mean distance (mm) from each estimated point to the closest ground-truth point.

    ``reference_points`` (default ``points``) is the ground-truth point set searched: pass the dense
    mesh vertices there, since a sparse reference set inflates every nearest distance."""
    ref = points if reference_points is None else reference_points
    d, _ = cKDTree(pose_gt.apply(ref)).query(pose_est.apply(points), k=1)
    return float(np.mean(d))


def _sym_gt_points(pose_gt: Pose, points: np.ndarray, syms: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(S, N, 3) ground-truth points under every symmetry: ``R_gt (S x + t_s) + t_gt``."""
    Rs, ts = syms
    # One batched product with the composed transforms R_gt S and R_gt t_s + t_gt (4x faster than
    # an einsum over the symmetries followed by the pose).
    A = pose_gt.R @ Rs
    b = ts @ pose_gt.R.T + pose_gt.t
    return np.matmul(points[None], A.transpose(0, 2, 1)) + b[:, None, :]


def _sym_chunks(syms: tuple[np.ndarray, np.ndarray] | None, n_points: int):
    Rs, ts = syms if syms is not None else _identity_syms()
    step = max(1, 2_000_000 // max(n_points, 1))  # bound memory to ~2M points per chunk
    for i in range(0, len(Rs), step):
        yield Rs[i:i + step], ts[i:i + step]


def mssd(pose_est: Pose, pose_gt: Pose, points: np.ndarray, syms: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """Maximum Symmetry-aware Surface Distance (mm): min over symmetries of the max point distance."""
    est = pose_est.apply(points)
    best = np.inf
    for chunk in _sym_chunks(syms, len(points)):
        d2 = np.square(_sym_gt_points(pose_gt, points, chunk) - est[None]).sum(axis=2)
        best = min(best, float(np.sqrt(d2.max(axis=1).min())))
    return best


def mspd(
    pose_est: Pose, pose_gt: Pose, points: np.ndarray, K: np.ndarray, syms: tuple[np.ndarray, np.ndarray] | None = None
) -> float:
    """Maximum Symmetry-aware Projection Distance (px)."""
    est = project_points(pose_est.apply(points), K)
    best = np.inf
    for chunk in _sym_chunks(syms, len(points)):
        gts = _sym_gt_points(pose_gt, points, chunk)
        S, N, _ = gts.shape
        gt_px = project_points(gts.reshape(-1, 3), K).reshape(S, N, 2)
        best = min(best, float(np.sqrt(np.square(gt_px - est[None]).sum(axis=2).max(axis=1).min())))
    return best


def paired_point_errors(est_cam: np.ndarray, gt_cam: np.ndarray, K: np.ndarray) -> dict[str, float]:
    """ADD, ADD-S, MSSD (mm) and MSPD (px) between two camera-frame point sets (N, 3) that pair up
    row by row: an articulated object's vertices at the estimated and at the true pose and joint
    values (no symmetries)."""
    d = np.linalg.norm(est_cam - gt_cam, axis=1)
    nn, _ = cKDTree(gt_cam).query(est_cam, k=1)
    px = np.linalg.norm(project_points(est_cam, K) - project_points(gt_cam, K), axis=1)
    return {"add_mm": float(d.mean()), "adds_mm": float(np.mean(nn)), "mssd_mm": float(d.max()), "mspd_px": float(px.max())}


def vsd_errors(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    diameter_mm: float,
    taus_frac: Sequence[float] = tuple(VSD_TAUS_FRAC),
    delta_mm: float = VSD_DELTA_MM,
) -> list[float]:
    """Visible Surface Discrepancy (BOP'19, step cost, distances normalised by the diameter), one
    error per tau. ``depth_est``/``depth_gt`` are renders of the object alone at the two poses,
    ``depth_test`` the image's depth (all in mm, 0 = no value)."""
    from finepose.data.gt_info import visible_mask

    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(depth_gt, K)
    dist_est = depth_to_distance(depth_est, K)
    visib_gt = visible_mask(dist_gt, dist_test, delta_mm)
    visib_est = visible_mask(dist_est, dist_test, delta_mm) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    if union_count == 0:
        return [1.0] * len(taus_frac)
    comp_count = union_count - int(inter.sum())
    d = np.abs(dist_gt[inter] - dist_est[inter]) / diameter_mm
    return [float((np.sum(d >= tau) + comp_count) / union_count) for tau in taus_frac]


def recall(errors: np.ndarray, threshold: float | np.ndarray) -> float:
    """Share of errors strictly below ``threshold`` (a missing estimate is ``inf``)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    return float(np.mean(e < threshold))


def average_recall(errors: np.ndarray, thresholds: np.ndarray) -> float:
    """Mean over thresholds of the recall. ``thresholds`` is (T,) shared, or (N, T) per target
    (e.g. MSSD thresholds scaled by each target's object diameter)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    th = np.asarray(thresholds, dtype=np.float64)
    if th.ndim == 1:
        return float(np.mean(e[:, None] < th[None, :]))
    return float(np.mean(e[:, None] < th))


def ar_mssd(errors_mm: np.ndarray, diameters_mm: np.ndarray) -> float:
    """BOP'19 AR_MSSD over targets: thresholds 0.05..0.5 x each object's diameter."""
    return average_recall(errors_mm, np.outer(diameters_mm, MSSD_THRESHOLDS_FRAC))


def ar_mspd(errors_px: np.ndarray, image_width: int = 640) -> float:
    """BOP'19 AR_MSPD over targets: thresholds 5..50 px scaled by image width / 640."""
    return average_recall(errors_px, MSPD_THRESHOLDS_PX * image_width / 640.0)


def ar_vsd(errors_per_tau: np.ndarray) -> float:
    """BOP'19 AR_VSD from (N, n_taus) VSD errors: mean recall over taus and thresholds 0.05..0.5."""
    e = np.asarray(errors_per_tau, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    return float(np.mean(e[:, :, None] < VSD_THRESHOLDS[None, None, :]))


# ---------------------------------------------------------------- thesis metrics
def viewpoint_mpe(pose_est: Pose, pose_gt: Pose) -> float:
    """Mean pose error term of the thesis: distance between the unit viewing directions (model frame,
    object towards camera) of estimate and truth; 0 (same) .. 2 (opposite)."""
    a = pose_est.camera_center_model
    b = pose_gt.camera_center_model
    return float(np.linalg.norm(a / np.linalg.norm(a) - b / np.linalg.norm(b)))


def azimuth_elevation_errors_deg(pose_est: Pose, pose_gt: Pose) -> tuple[float, float]:
    """Absolute azimuth error (wrapped to 0..180) and elevation error of the two viewpoints, deg."""
    ve, vg = pose_to_viewpoint(pose_est), pose_to_viewpoint(pose_gt)
    daz = abs((ve.azimuth_deg - vg.azimuth_deg + 180.0) % 360.0 - 180.0)
    return float(daz), float(abs(ve.elevation_deg - vg.elevation_deg))


def contour_re_rmse(
    model_points_px: np.ndarray, image_points_px: np.ndarray, model_visible: np.ndarray | None = None,
    image_occluded: np.ndarray | None = None, more_image_points_px: np.ndarray | None = None,
    more_image_occluded: np.ndarray | None = None,
) -> tuple[float, float]:
    """The thesis's RE and RMSE between a projected model contour and the observed image contour.

    Both are expressed in normalised contour coordinates: the observed contour's bounding box is
    scaled to the unit square (so the numbers do not depend on object size). RE is the mean, RMSE
    the root mean square of the distance from each (visible) model point to the observed contour
    polyline ``image_points_px`` (M, 2), closed and densely resampled.

    ``image_occluded`` (M,) flags observed stretches that may be where something else hides the
    object (an occluder's edge or the box border, not the object's own outline): the box is still
    the whole outline's, but model points whose nearest observed point lies on such a stretch are
    left out, since no outline of the object was seen there. ``more_image_points_px`` (K, 2), with
    ``more_image_occluded`` (K,), is more of the observed outline already sampled densely (under a
    pixel apart; the boundaries of a mask's other pieces where an occluder cuts the object in
    two): it joins the polyline's points and the box. The box is the whole outline's so that a
    mostly hidden object's few unflagged pixels do not set the scale."""
    from finepose.render.contour import resample_closed

    obs = np.asarray(image_points_px, dtype=np.float64)
    mod = np.asarray(model_points_px, dtype=np.float64)
    if model_visible is not None:
        mod = mod[np.asarray(model_visible, dtype=bool)]
    if len(mod) == 0 or len(obs) < 2:
        return float("nan"), float("nan")
    n_dense = max(8 * len(obs), 400)
    flags = np.zeros((len(obs), 1)) if image_occluded is None else np.asarray(image_occluded, dtype=np.float64).reshape(-1, 1)
    dense, dense_flag = resample_closed(obs, n_dense, flags)
    dense_occ = dense_flag[:, 0] >= 0.5
    if more_image_points_px is not None and len(more_image_points_px):
        more = np.asarray(more_image_points_px, dtype=np.float64).reshape(-1, 2)
        more_occ = np.zeros(len(more), bool) if more_image_occluded is None else np.asarray(more_image_occluded, bool)
        dense, dense_occ = np.vstack([dense, more]), np.concatenate([dense_occ, more_occ])
    if dense_occ.all():
        return float("nan"), float("nan")
    lo, hi = dense.min(axis=0), dense.max(axis=0)
    scale = 1.0 / max(float(np.max(hi - lo)), 1e-9)
    d, j = cKDTree(dense * scale).query(mod * scale, k=1)
    d = d[~dense_occ[j]]
    if len(d) == 0:
        return float("nan"), float("nan")
    return float(np.mean(d)), float(np.sqrt(np.mean(d**2)))
