"""Outlier rejection (PROSAC) and the ensemble of shape features (thesis §3.2.2.4, SPEC §6 steps 3-4)."""

from __future__ import annotations

import numpy as np

from finepose.fine.features import Matches, bhog_matches, chamfer_matches, shape_context_matches
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose

FEATURES = ("bhog", "shape-context", "chamfer", "ensemble")
SOURCES = FEATURES[:-1]  # the single sources the ensemble combines


def prosac_inliers(
    matches: Matches, model_3d: np.ndarray, image_pts: np.ndarray, camera: Camera, init_pose: Pose,
    reproj_px: float = 6.0, max_turn_deg: float = 35.0, local_optimization: bool = True,
) -> Matches:
    """Matches consistent with one rigid pose, by PROSAC (OpenCV's USAC PnP, samples drawn from the
    best-quality matches first). A consensus pose far from ``init_pose`` is taken for a degenerate
    fit (contour points are nearly coplanar) and the inliers are then judged at ``init_pose``.
    ``local_optimization=False`` drops USAC's local optimisation of the consensus (OpenCV's
    ``UsacParams`` form of the call, which takes no initial guess): about 1.6 instead of 7 ms for
    70 matches, for the articulated anchors' many small per-link sets."""
    import cv2

    if len(matches) < 6:
        return matches
    order = np.argsort(-matches.quality)
    m = matches.subset(order)
    obj = np.ascontiguousarray(model_3d[m.model_idx], dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(image_pts[m.image_idx], dtype=np.float64).reshape(-1, 1, 2)
    inl = None
    try:
        if local_optimization:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                obj, img, camera.K, None, cv2.Rodrigues(init_pose.R)[0], init_pose.t.reshape(3, 1).copy(), useExtrinsicGuess=True,
                iterationsCount=200, reprojectionError=float(reproj_px), confidence=0.99, flags=cv2.USAC_PROSAC,
            )
        else:
            ok, _, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, camera.K, None, params=_prosac_without_lo(reproj_px))
        if ok:
            R = cv2.Rodrigues(rvec)[0]
            turn = np.degrees(np.arccos(np.clip((np.trace(R @ init_pose.R.T) - 1) / 2, -1, 1)))
            if turn > max_turn_deg or tvec[2, 0] <= 0:
                inl = None
    except cv2.error:
        inl = None
    if inl is None or len(inl) < 6:
        # Judge the matches at the initial pose instead, with a looser gate.
        uv = camera.project(init_pose.apply(model_3d[m.model_idx]))
        err = np.linalg.norm(uv - image_pts[m.image_idx], axis=1)
        keep = err <= np.percentile(err, 60)
        return m.subset(keep)
    return m.subset(np.sort(inl.ravel()))


def _prosac_without_lo(reproj_px: float):
    import cv2

    p = cv2.UsacParams()
    p.sampler, p.score, p.loMethod = cv2.SAMPLING_PROSAC, cv2.SCORE_METHOD_MSAC, cv2.LOCAL_OPTIM_NULL
    p.maxIterations, p.confidence, p.threshold = 200, 0.99, float(reproj_px)
    return p


def source_matches(name: str, model_pts, model_ang, image_pts, image_ang, model_ok, image_ok) -> Matches:
    if name == "bhog":
        return bhog_matches(model_pts, image_pts, model_ok, image_ok)
    if name == "shape-context":
        return shape_context_matches(model_pts, model_ang, image_pts, image_ang, model_ok, image_ok)
    if name == "chamfer":
        return chamfer_matches(model_pts, model_ang, image_pts, image_ang, model_ok, image_ok)
    raise ValueError(f"unknown feature source {name!r} (use {', '.join(FEATURES)})")


def ensemble_matches(
    per_source: dict[str, Matches], image_pts: np.ndarray, projected_model: np.ndarray, n_clusters: int = 16, seed: int = 0,
) -> Matches:
    """Keep, for each model point, the matches of the sources that agree: their image points fall in
    one k-means cluster of the image contour. Of those, the image point closest to the model
    point's projection (smallest reprojection error) is kept (thesis §3.2.2.4)."""
    from scipy.cluster.vq import kmeans2

    k = int(min(n_clusters, max(2, len(image_pts) // 4)))
    _, labels = kmeans2(np.asarray(image_pts, float), k, iter=50, minit="++", seed=seed)
    cand: dict[int, list[tuple[int, float]]] = {}
    for m in per_source.values():
        for mi, ii, q in zip(m.model_idx.tolist(), m.image_idx.tolist(), m.quality.tolist()):
            cand.setdefault(mi, []).append((ii, q))
    mi_out, ii_out, q_out = [], [], []
    for mi, lst in cand.items():
        if len(lst) < 2:
            continue
        labs = [int(labels[i]) for i, _ in lst]
        lab = min(set(labs), key=lambda v: (-labs.count(v), v))  # most votes, then the lowest label
        votes = labs.count(lab)
        if votes < 2:
            continue
        agree = [(i, q) for (i, q), l in zip(lst, labs) if l == lab]
        errs = [float(np.hypot(*(image_pts[i] - projected_model[mi]))) for i, _ in agree]
        j = int(np.argmin(errs))
        mi_out.append(mi)
        ii_out.append(agree[j][0])
        q_out.append(float(np.mean([q for _, q in agree])) * votes / len(per_source))
    if not mi_out:
        return Matches(np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    return Matches(np.array(mi_out), np.array(ii_out), np.array(q_out))
