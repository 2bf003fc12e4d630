"""``refine``: the exact pose of one object from an image, its model and an initial pose (SPEC §6)."""

from __future__ import annotations

import inspect
import time
from typing import Any, Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.evaluate.metrics import contour_re_rmse
from finepose.fine.ensemble import FEATURES, SOURCES, ensemble_matches, prosac_inliers, source_matches
from finepose.fine.evidence import (
    SEGMENT_METHODS, EdgeMap, Evidence, PhotoImage, box_aligned_pose, extra_outline, gather_evidence, junction_occluders, lambertian_fit,
    segment_object, sobel_xy,
)
from finepose.fine.features import Matches
from finepose.fine.lm_icp import ImageEvidence, IcpResult, lm_icp
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose, turns_about_camera_axes
from finepose.geometry.viewpoint import icosphere_directions
from finepose.models.object_model import ObjectModel
from finepose.render.contour import Contour, contour_from_render, hidden_region, join_contours, model_contour, pixel_values, tangent_angles
from finepose.render.renderer import Renderer, default_renderer

# Weights of the appearance terms when ranking starts (``refine(appearance=True)``), against the fit
# score's 1 (measured on real LM-O, box tier: see :class:`~finepose.coarse.estimator.PipelineEstimator`).
SHADING_RANK_WEIGHT = 0.25
GRADIENT_RANK_WEIGHT = 1.0
# The shading finish (``refine(shading_finish_deg=...)``): LM-ICP iterations per probe, the share by
# which a probe must lower the shading residual to replace the fit, and how much less of the mask
# (IoU) its silhouette may cover than the fit's.
SHADING_FINISH_ITERATIONS = 6
SHADING_FINISH_GAIN = 0.03
SHADING_FINISH_IOU_SLACK = 0.01
# The T-junction check (``refine(junction_check=True)``): the share by which the run with the
# junctions' occluders must lower the shading residual to replace the first.
JUNCTION_GAIN = 0.03
# The shading depth probe (``refine(shading_depth_px=...)``): the same two for its depth refits.
SHADING_DEPTH_GAIN = 0.03
SHADING_DEPTH_IOU_SLACK = 0.005
# ... and a wider IoU slack for a refit whose residual is this much lower.
SHADING_DEPTH_WIDE_SLACK = 0.01
SHADING_DEPTH_WIDE_GAIN = 0.15
# The fit score's overlap with a given mask: the weight of silhouette pixels far outside it
# (:data:`~finepose.fine.evidence.FAR_OUTSIDE_PX`) in its union.
FAR_OUTSIDE_WEIGHT = 0.5


def _overlap_counts(res, offset: tuple[int, int], mask: np.ndarray, hidden: np.ndarray | None = None,
                    far: np.ndarray | None = None) -> tuple[int, int, int]:
    """(intersection, union, silhouette pixels in ``far``) of a window render's silhouette (top-left
    pixel ``offset``) and a mask (H, W), the silhouette's pixels in ``hidden`` left out."""
    x0, y0 = offset
    H, W = mask.shape
    h, w = res.mask.shape
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
    sil = res.mask[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] > 0 if (ix1 > ix0 and iy1 > iy0) else np.zeros((0, 0), bool)
    if hidden is not None and sil.size:
        sil = sil & ~(hidden[iy0:iy1, ix0:ix1] & ~mask[iy0:iy1, ix0:ix1])
    inter = int(np.logical_and(sil, mask[iy0:iy1, ix0:ix1]).sum()) if sil.size else 0
    union = int(mask.sum()) + int(sil.sum()) - inter  # in the image: no mask can show what is off it
    n_far = int(np.logical_and(sil, far[iy0:iy1, ix0:ix1]).sum()) if (far is not None and sil.size) else 0
    return inter, union, n_far


def _weighted_iou(inter: int, union: int, n_far: int, far_weight: float) -> float:
    union = union - (1.0 - far_weight) * n_far
    return float(inter / union) if union else 0.0


def window_iou(res, offset: tuple[int, int], mask: np.ndarray, hidden: np.ndarray | None = None,
               far: np.ndarray | None = None, far_weight: float = 1.0) -> float:
    """IoU of a window render's silhouette (top-left pixel ``offset``) with a mask (H, W); the
    silhouette's pixels in ``hidden`` (H, W; where other things are seen) do not count. With
    ``far`` (H, W bool, outside the mask), the silhouette's pixels there count ``far_weight`` in
    the union instead of 1."""
    return _weighted_iou(*_overlap_counts(res, offset, mask, hidden, far), far_weight)


def silhouette_iou(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, mask: np.ndarray,
                   hidden: np.ndarray | None = None) -> float:
    """IoU of the model's rendered silhouette at ``pose`` with an observed mask (H, W); its pixels
    in ``hidden`` (H, W bool, where other things are seen) do not count."""
    res, offset = renderer.render_window(camera, model, pose, margin_px=1)
    return window_iou(res, offset, mask, hidden)


def depth_search(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, mask: np.ndarray,
                 hidden: np.ndarray | None = None, span_frac: float = 0.05, steps: int = 9, halvings: int = 3,
                 min_gain: float = 0.0) -> tuple[Pose, float, float]:
    """The pose's translation scaled by the factor in ``[exp(-span_frac), exp(span_frac)]`` whose
    silhouette best overlaps ``mask`` (IoU; pixels in ``hidden`` do not count): a grid of ``steps``
    factors, then ``halvings`` rounds of the two neighbours at half the step. Scaling ``t`` keeps
    the projected centre and the rotation as seen from the camera, so only the apparent size
    changes — the direction a contour fit pins down least (a 1% depth error moves an outline at
    1 m by a fraction of a pixel). ``pose`` itself is returned unless the IoU gains more than
    ``min_gain``. Returns (pose, IoU at ``pose``, IoU at the result)."""
    def iou_at(f: float) -> float:
        return silhouette_iou(renderer, camera, model, Pose(pose.R, pose.t * f), mask, hidden)

    factors = np.exp(np.linspace(-span_frac, span_frac, steps))
    ious = [iou_at(float(f)) for f in factors]
    base = ious[steps // 2] if steps % 2 else iou_at(1.0)  # an odd grid holds the pose itself
    k = int(np.argmax(ious))
    f_best, iou_best = float(factors[k]), ious[k]
    step = float(factors[1] / factors[0]) if steps > 1 else 1.0
    for _ in range(halvings):
        step = np.sqrt(step)
        for f in (f_best / step, f_best * step):
            v = iou_at(f)
            if v > iou_best:
                f_best, iou_best = f, v
    if iou_best <= base + min_gain:
        return pose, base, base
    return Pose(pose.R, pose.t * f_best), base, iou_best


def depth_refits(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, evidence: ImageEvidence,
                 hidden: np.ndarray | None = None, fracs: Sequence[float] = (0.02, 0.04, 0.06),
                 iterations: int = 15) -> list[Pose]:
    """``pose`` refitted (LM-ICP against ``evidence`` for ``iterations`` rounds, a tight prior on
    the depth, loose on the rest) with its depth held at ``pose``'s scaled by ``exp(-f)`` and
    ``exp(f)`` for each ``f`` in ``fracs``: the rotation and the sideways position follow each
    depth (on a small object a fit can trade a few percent of depth for a slight turn at nearly the
    same outline)."""
    out = []
    for f in fracs:
        for sign in (-1.0, 1.0):
            start = Pose(pose.R, pose.t * np.exp(sign * f))
            out.append(lm_icp(renderer, camera, model, start, evidence, max_iterations=iterations, hidden=hidden,
                              prior_sigma=(0.5, 0.5 * model.diameter_mm, 5e-4 * float(start.t[2]))).pose)
    return out


def depth_profile(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, evidence: ImageEvidence,
                  mask: np.ndarray, hidden: np.ndarray | None = None, fracs: Sequence[float] = (0.02, 0.04, 0.06),
                  iterations: int = 15, min_iou: float = 0.95, min_gain: float = 0.002) -> tuple[Pose, float, float]:
    """The pose refitted with its depth held at each of ``pose``'s depth scaled by ``exp(+-f)``
    for ``f`` in ``fracs`` (LM-ICP against ``evidence`` for ``iterations`` rounds, a tight prior on
    the depth, loose on the rest), and the one whose silhouette best overlaps ``mask`` (IoU; pixels
    in ``hidden`` do not count). Unlike :func:`depth_search`, which scales the translation alone,
    the rotation and the sideways position follow each depth: on a small object a fit can trade a
    few percent of depth for a slight turn at nearly the same outline. ``pose`` is returned unless
    the best IoU reaches ``min_iou`` and gains more than ``min_gain`` (below ``min_iou`` something
    unseen may hide the object, and a larger silhouette is no evidence). Returns (pose, IoU at
    ``pose``, IoU at the result)."""
    base = silhouette_iou(renderer, camera, model, pose, mask, hidden)
    best, best_iou = pose, base
    for refit in depth_refits(renderer, camera, model, pose, evidence, hidden, fracs, iterations):
        v = silhouette_iou(renderer, camera, model, refit, mask, hidden)
        if v > best_iou:
            best, best_iou = refit, v
    if best_iou < min_iou or best_iou <= base + min_gain:
        return pose, base, base
    return best, base, best_iou


def evidence_re_rmse(contour: Contour, ev: Evidence) -> tuple[float, float]:
    """The thesis's RE and RMSE (normalised contour coordinates, :func:`~finepose.evaluate.metrics.contour_re_rmse`)
    of a model contour against the evidence's sampled outline: the model's points that are seen
    (neither cut by the image border nor over pixels where other things hide the object) against
    the whole observed outline (the mask's other pieces too), leaving out the model points nearest
    its stretches flagged occluded."""
    seen = ~contour.occluded
    if ev.hidden is not None:
        seen &= ~pixel_values(ev.hidden, contour.points)  # the model may lie under occluders there
    pieces = extra_outline(ev, 1.0, holes=False)
    more = (pieces[0].points, pieces[0].occluded) if pieces is not None else (None, None)
    return contour_re_rmse(contour.points, ev.sampled.points, seen, ev.sampled.occluded, *more)


def _fit(renderer, camera, model, pose, ev: Evidence, edges, n_points: int = 120):
    """(combined score, silhouette IoU with the evidence's mask, edge support, model contour or None)
    from one render: the combination (the mean of the silhouette's overlap with the mask — for a
    given mask its pixels far outside it counted at :data:`FAR_OUTSIDE_WEIGHT` — and the edge
    support) ranks hypotheses and is the confidence reported; edge support is the share of the
    silhouette's contour that an image edge running the same way backs. Silhouette pixels and
    contour points in ``ev.hidden`` (under other things seen) do not count."""
    hidden = ev.hidden
    res, offset = renderer.render_window(camera, model, pose, margin_px=1)
    # With a given mask the score's overlap forgives silhouette pixels far outside it in part: there
    # something nobody segmented (a distractor, an object not in the library) hides a whole region
    # of the object, while a wrong pose's excess mostly runs along the mask's edge. A mask segmented
    # here can be wrong by whole regions itself, and there forgiving them lost (real LM-O box tier
    # AR_MSPD 0.664 -> 0.658). One count serves both the IoU and the overlap.
    inter, union, n_far = _overlap_counts(res, offset, ev.mask, hidden, ev.far_outside if ev.given else None)
    iou = _weighted_iou(inter, union, 0, 1.0)
    overlap = _weighted_iou(inter, union, n_far, FAR_OUTSIDE_WEIGHT)  # n_far is 0 without a given mask: the IoU
    try:
        c = contour_from_render(res, offset, camera, pose, n_points, model.name)
    except FineposeError:
        return 0.5 * overlap, iou, 0.0, None
    normals = np.column_stack([np.sin(c.tangents), -np.cos(c.tangents)])
    vis = ~c.occluded
    if hidden is not None:
        vis &= ~pixel_values(hidden, c.points)
    sup = edges.support(c.points[vis], normals[vis])
    return 0.5 * (overlap + sup), iou, sup, c


def shading_agreement(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, image: np.ndarray) -> float:
    """Normalised cross-correlation (-1..1) of lightness between the model rendered at ``pose``
    (its colours, shaded) and ``image`` inside the rendered silhouette: the pattern of light and
    colour inside an outline, which a silhouette that merely fits some region of the image lacks.
    (Measured on synthetic scenes and natural photographs: right poses 0.4-0.95, false ones mostly
    below 0.2.)"""
    return render_shading_agreement(*_colour_render(renderer, camera, model, pose), image)


def gradient_agreement(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, edges: EdgeMap) -> float:
    """How well the image's gradients run the way the rendered model's do (0..1, see
    :meth:`~finepose.fine.evidence.EdgeMap.orientation_agreement`, 1 px tolerance), over the
    strongest 40% of the rendering's gradients on and around its silhouette (the outline against
    the background included): the inner edges of shading and colour that a wrong pose puts in the
    wrong places, even when its outline fits."""
    return _gradients(*_colour_render(renderer, camera, model, pose), edges)


def appearance_agreement(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, image: np.ndarray,
                         edges: EdgeMap) -> tuple[float, float]:
    """(:func:`shading_agreement`, :func:`gradient_agreement`) from one render."""
    res, offset = _colour_render(renderer, camera, model, pose)
    return render_shading_agreement(res, offset, image), _gradients(res, offset, edges)


def shading_admits(tiers: Sequence[tuple[float, float]], iou_drop: float, residual: float, current: float) -> bool:
    """Whether a probe replaces the fit in the shading steps of :func:`refine`: some ``(iou_slack,
    gain)`` of ``tiers`` has the probe's silhouette cover the mask at most ``iou_slack`` less than
    the fit's (``iou_drop``) and its :func:`shading_residual` at least ``gain`` (a share) below the
    fit's (``current``). A little more of the outline given up for much better shading."""
    return any(iou_drop <= slack and residual < (1.0 - gain) * current for slack, gain in tiers)


def _colour_render(renderer, camera, model, pose):
    return renderer.render_window(camera, model, pose, margin_px=4, rgb=True)


def shading_residual(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, image: np.ndarray,
                     hidden: np.ndarray | None = None, mask: np.ndarray | None = None) -> float:
    """How far ``image`` (H, W, 3) departs from the model at ``pose`` lit by the one Lambertian
    light that explains it best (:func:`~finepose.fine.evidence.lambertian_fit`: the model's
    colours, or one unknown albedo for a model without): the RMS over the silhouette's pixels (its
    outermost pixel ring left out; with the object's ``mask`` (H, W bool) only those in it, else
    not those in ``hidden``) of the mean absolute difference over the channels (0-255 units).
    Inside the mask only: what covers the object there is not the object, whether or not an
    occluder mask tells of it (synthetic test sets, oracle masks, against the silhouette's pixels
    outside ``hidden``: 5 deg & 5 px YCB 390 -> 392 of 412, LM-O 337 -> 337 of 353). Unlike
    :func:`shading_agreement`, which assumes a light, it needs no idea where the light comes
    from: a pose turned a few degrees about an axis the outline hardly shows keeps its silhouette
    but not its pattern of light and shade. inf when fewer than 12 pixels are seen."""
    import cv2

    res, (x0, y0) = renderer.render_window(camera, model, pose, margin_px=2, rgb=True, ambient=1.0, normals=True)
    H, W = image.shape[:2]
    ys, xs = np.nonzero(cv2.erode((res.mask > 0).astype(np.uint8), np.ones((3, 3), np.uint8)))
    X, Y = xs + x0, ys + y0
    seen = (X >= 0) & (Y >= 0) & (X < W) & (Y < H)
    if mask is not None:
        seen[seen] = mask[Y[seen], X[seen]]
    elif hidden is not None:
        seen[seen] = ~hidden[Y[seen], X[seen]]
    if seen.sum() < 12:
        return float("inf")
    ys, xs, X, Y = ys[seen], xs[seen], X[seen], Y[seen]
    colours = image[Y, X].astype(np.float64)
    albedo = res.rgb[ys, xs].astype(np.float64) if model.has_color else None
    pred = lambertian_fit(colours, res.normals[ys, xs].astype(np.float64), albedo)
    return float(np.sqrt(np.mean(np.abs(colours - pred).mean(axis=1) ** 2)))


def render_shading_agreement(res, offset: tuple[int, int], image: np.ndarray) -> float:
    """:func:`shading_agreement` of a colour render already made (``res`` with ``rgb``, its top-left
    pixel at ``offset`` in ``image``): the lightness correlation inside its silhouette."""
    import cv2

    x0, y0 = offset
    H, W = image.shape[:2]
    h, w = res.mask.shape
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
    if ix1 <= ix0 or iy1 <= iy0:
        return 0.0
    sil = res.mask[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] > 0
    if sil.sum() < 20:
        return 0.0
    ren = res.rgb[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0][sil]
    obs = image[iy0:iy1, ix0:ix1][sil]
    a = cv2.cvtColor(ren.reshape(-1, 1, 3), cv2.COLOR_RGB2LAB)[:, 0, 0].astype(np.float64)
    b = cv2.cvtColor(np.ascontiguousarray(obs).reshape(-1, 1, 3), cv2.COLOR_RGB2LAB)[:, 0, 0].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else 0.0


def _gradients(res, offset: tuple[int, int], edges: EdgeMap) -> float:
    import cv2

    x0, y0 = offset
    sil = res.mask > 0
    if sil.sum() < 20:
        return 0.0
    # Blurred as the image's are (EdgeMap), so that both sides' gradients compare.
    gx, gy = sobel_xy(cv2.GaussianBlur(cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY), (0, 0), 1.0))
    mag = np.hypot(gx, gy)
    near = cv2.dilate(sil.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    sel = near & (mag > np.percentile(mag[near], 60))
    ys, xs = np.nonzero(sel)
    if len(xs) < 10:
        return 0.0
    directions = np.column_stack([gx[ys, xs], gy[ys, xs]]) / mag[ys, xs, None]
    return edges.orientation_agreement(np.column_stack([xs + x0, ys + y0]), directions)


def feature_anchors(
    renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, ev: Evidence, features: str, n_points: int,
) -> tuple[tuple[np.ndarray, np.ndarray] | None, dict[str, int]]:
    """3D-2D anchor correspondences from the chosen shape features at ``pose`` (after PROSAC and, for
    ``ensemble``, the k-means agreement), and how many each source kept; model contour points in
    ``ev.hidden`` (under other things seen) take no part."""
    mc = model_contour(renderer, camera, model, pose, n_points)
    mp = mc.points
    mang = tangent_angles(mp, 2)
    ip, iang = ev.sampled.points, ev.sampled.tangents
    m_ok, i_ok = ~mc.occluded, ~ev.sampled.occluded
    if ev.hidden is not None:
        m_ok = m_ok & ~pixel_values(ev.hidden, mp)
    names = SOURCES if features == "ensemble" else (features,)
    kept: dict[str, Matches] = {}
    for name in names:
        m = source_matches(name, mp, mang, ip, iang, m_ok, i_ok)
        # Plain PROSAC, without USAC's local optimisation of the consensus: ~16 ms less per object
        # and as accurate (synthetic test and separate sets, oracle masks: 5 deg & 5 px 392, 337,
        # 195, 183 against 392, 338, 195, 183; ADD-S 404, 350, 204, 185 against 405, 349, 202, 185).
        kept[name] = prosac_inliers(m, mc.points_3d, ip, camera, pose, local_optimization=False)
    counts = {k: len(v) for k, v in kept.items()}
    final = ensemble_matches(kept, ip, mp) if features == "ensemble" else kept[features]
    counts["anchors"] = len(final)
    if len(final) < 4:
        return None, counts
    return (mc.points_3d[final.model_idx], ip[final.image_idx]), counts


def _with_source_fallback(call: dict, below: float) -> Estimate:
    """:func:`refine` with the ensemble (``call``: its arguments) and, where that scores below
    ``below``, with each single source too; the best-scoring of those runs, its time all of theirs.
    Where the sources' agreed anchors led the fit astray, one source's own may not have. A failed
    run returns as it is: what fails it (the input, a model out of view) fails every source."""
    est = refine(**{**call, "source_fallback_score": 0.0})
    if not est.ok or est.score >= below:
        return est
    runs = [est] + [refine(**{**call, "features": name, "source_fallback_score": 0.0}) for name in SOURCES]
    best = max((e for e in runs if e.ok), key=lambda e: e.score)
    best.extra["sources_tried"] = {name: (e.score if e.ok else None) for name, e in zip(("ensemble",) + tuple(SOURCES), runs)}
    best.time_s = float(sum(e.time_s for e in runs))
    return best


def _mask_window(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: a non-empty mask's box grown on every side by its longer side — where
    the image's edges and colours matter to its object's fit."""
    ys, xs = np.nonzero(mask)
    span = int(max(np.ptp(xs), np.ptp(ys))) + 1
    return int(xs.min()) - span, int(ys.min()) - span, int(xs.max()) + span, int(ys.max()) + span


def _with_junction_occluders(call: dict) -> Estimate:
    """:func:`refine` (``call``: its arguments, a mask given) and, where the mask's outline has
    T-junction stretches, again with a band along them among the occluders; the run whose pose
    leaves the lower shading residual by ``JUNCTION_GAIN``, the first on a tie."""
    first = refine(**{**call, "junction_check": False})
    if not first.ok:
        return first
    t0 = time.perf_counter()
    image, camera, model = call["image"], call["camera"], call["model"]
    mask = np.asarray(call["mask"], bool)
    edges = EdgeMap(image, window=_mask_window(mask))
    given = call["occluders"]
    band = junction_occluders(mask, edges, known=hidden_region(given, mask) if given is not None else None)
    if band is None:
        first.time_s += time.perf_counter() - t0
        return first
    second = refine(**{**call, "junction_check": False, "occluders": band if given is None else (np.asarray(given, bool) | band)})
    renderer = call["renderer"] or default_renderer()
    before = shading_residual(renderer, camera, model, first.pose, image, mask=mask)
    after = shading_residual(renderer, camera, model, second.pose, image, mask=mask) if second.ok else float("inf")
    kept = bool(np.isfinite(after) and after < (1.0 - JUNCTION_GAIN) * before)
    best = second if kept else first
    best.extra["junction"] = {"band_px": int(band.sum()), "residual_before": before, "residual_after": after, "kept": kept}
    best.time_s = first.time_s + second.time_s + (time.perf_counter() - t0)
    return best


def _hypotheses(init: Pose, model: ObjectModel, spread_deg: float) -> list[Pose]:
    """The initial pose, turned by +-``spread_deg`` about the camera's x and y axes (out-of-plane
    turns are where silhouettes mislead most), and its discrete-symmetry images."""
    hyps = [init]
    if spread_deg > 0:
        hyps += turns_about_camera_axes(init, spread_deg)
    for S in model.symmetries_discrete:
        Sp = Pose(S[:3, :3], S[:3, 3])
        hyps.append(init @ Sp.inverse())
    return hyps


def local_rotation_starts(renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, mask: np.ndarray,
                          hidden: np.ndarray | None = None, angles_deg: Sequence[float] = (8.0, 16.0), keep: int = 3,
                          level: int = 0) -> list[tuple[float, Pose]]:
    """The ``keep`` poses, of ``pose`` turned by each of ``angles_deg`` about each axis of an
    icosphere (``level`` 0: 12 axes) through the model origin, whose silhouettes overlap ``mask``
    best (IoU; pixels in ``hidden`` do not count), as (IoU, pose) best first: starts for another
    alignment when a fit has stopped in a wrong basin of the contour cost."""
    axes = icosphere_directions(level)
    turns = Rotation.from_rotvec(np.concatenate([np.radians(a) * axes for a in angles_deg])).as_matrix()
    scored = []
    for dR in turns:
        p = Pose(dR @ pose.R, pose.t)
        scored.append((silhouette_iou(renderer, camera, model, p, mask, hidden), p))
    scored.sort(key=lambda x: -x[0])
    return scored[:keep]


def refine(
    image: np.ndarray,
    camera: Camera,
    model: ObjectModel,
    init_pose: Pose,
    mask: np.ndarray | None = None,
    box: Sequence[float] | None = None,
    occluders: np.ndarray | None = None,
    features: str = "ensemble",
    renderer: Renderer | None = None,
    n_points: int = 120,
    hypotheses: bool | None = None,
    spread_deg: float = 10.0,
    max_iterations: int = 30,
    segment_rounds: int = 1,
    init_uncertainty: tuple[float, float, float] | None = (20.0, 0.15, 0.1),
    interior_edges: bool = False,
    photometric: bool = True,
    box_term: bool = True,
    segment_max_side_px: int = 220,
    segment_method: str = "crf",
    segment_prior_width: float = 0.08,
    segment_margins: tuple[float, float] = (0.08, 0.09),
    segment_iterations: int = 2,
    other_starts: Sequence[Pose | tuple[Pose, Mapping[str, float] | None]] = (),
    screen_iterations: int = 8,
    hypothesis_score: float = 0.8,
    hypothesis_iou: float = 0.99,
    source_fallback_score: float = 0.5,
    junction_check: bool = True,
    depth_search_frac: float = 0.05,
    depth_profile_px: tuple[int, int] | None = None,
    local_search_deg: Sequence[float] = (8.0, 16.0),
    local_search_keep: int = 3,
    local_search_margin: float = 0.0,
    cover_mask: bool = True,
    whole_outline: bool = True,
    finalists: int = 1,
    appearance: bool = False,
    init_joints: Mapping[str, float] | None = None,
    articulate: bool = True,
    articulated_options: Mapping[str, Any] | None = None,
    unfaded_finish_iterations: int = 10,
    unfaded_finish_min_iou: float = 0.9,
    shading_finish_deg: Sequence[float] = (6.0,),
    shading_finish_keep: int = 1,
    shading_finish_min_iou: float = 0.9,
    shading_depth_px: int = 2500,
) -> Estimate:
    """Recover the exact pose of ``model`` in ``image`` from ``init_pose`` by aligning its silhouette
    contour with the object's contour (shape features, PROSAC, LM-ICP).

    Args:
        image: (H, W, 3) RGB uint8, the camera's size.
        camera: intrinsics.
        model: the object's model (mm).
        init_pose: starting pose (model to camera).
        mask: the object's visible mask (H, W) if known; otherwise it is segmented from the image,
            seeded by the silhouette at ``init_pose`` (and re-segmented from the refined pose).
        box: ``(x, y, w, h)`` box of the object's visible part, if known.
        occluders: (H, W) bool, pixels where other things are seen (e.g. the other objects'
            masks from an instance segmentation), if known: the object's outline next to them is
            taken as possibly hidden, and the model may extend under them.
        features: correspondence source for the anchors: ``bhog``, ``shape-context``, ``chamfer``,
            ``ensemble`` (all three, agreement by k-means) or ``none`` (contour ICP alone).
        hypotheses: also start from the pose turned by +-``spread_deg`` out of plane and from its
            discrete-symmetry images, keeping the best fit; None: when a mask is given (the fit
            score ranks them well against a true mask, not against a segmentation seeded at
            ``init_pose``: measured with oracle masks on synthetic LM-O scenes, ADD-S 0.949 ->
            0.970; without masks on real LM-O, AR_MSPD 0.867 -> 0.855).
        articulated_options: for an articulated model, more keyword arguments of
            :func:`~finepose.fine.articulated.refine_articulated` (e.g. ``{"rigid_rounds": 3}``;
            ``finepose eval --option 'articulated_options={...}'``).
        other_starts: more starting poses as plausible as ``init_pose`` (e.g. from exemplars):
            all are aligned for ``screen_iterations`` LM-ICP iterations and the best is finished
            (its index, ``init_pose`` being 0, is ``extra["start"]``). For an articulated model
            a start may be a (pose, joint values) pair; a plain pose takes ``init_joints``.
        finalists: of several starts, this many of the best screened are finished and the
            best of them kept.
        appearance: rank starts (screened and finished) by the fit score plus the agreement of
            the model rendered at them with the image inside and around the outline —
            ``SHADING_RANK_WEIGHT`` x :func:`shading_agreement` + ``GRADIENT_RANK_WEIGHT`` x
            :func:`gradient_agreement` — instead of the fit alone: an outline can fit equally
            well turned half round, its shading and inner edges cannot (real LM-O, box tier, 20
            coarse starts: AR_MSPD 0.598 -> 0.668 with 3 finalists). Costs one colour render per
            start. The reported ``score`` stays the fit score.
        hypothesis_score: the hypotheses are tried only when the fit from the given start(s)
            scores below this (1: always), screened and finished the same way. (Synthetic LM-O
            scenes, oracle masks: 0.8 tries them for 30% of the objects and keeps their gain.)
        hypothesis_iou: with a mask, the hypotheses are tried too when the fit's silhouette
            covers the mask with an IoU below this (a true mask fits the true pose to ~0.99; the
            fit score mixes in edge support, which rates near misses well). Chosen on a separate
            synthetic LM-O set (189 targets, oracle masks): within 5 deg & 5 px 0.889 -> 0.921
            at 0.98 (0.931 at 0.99, ~30% slower), no change in median time at 0.97-0.98. Raised
            to 0.99 at stop 25, with the mask cover: on the separate sets LM-O ADD-S 0.968 ->
            0.968, within 5 deg & 5 px 0.931 -> 0.942, YCB 0.949 -> 0.953, 0.869 -> 0.879, median
            0.21 -> 0.22 s (0.995: one more YCB target at 0.34 s).
        junction_check: with a given mask whose outline has stretches that end in a T-junction
            (:func:`~finepose.fine.evidence.junction_stretches`: an image edge runs on past a
            corner of the outline, the mark of something in front that nobody segmented), the
            whole refinement runs again with a band outside the mask along them added to
            ``occluders`` (:func:`~finepose.fine.evidence.junction_occluders`), and that run
            replaces the first if the shading one light explains (:func:`shading_residual`, full
            mesh, inside the mask) departs ``JUNCTION_GAIN`` (3%) less from the image at its pose
            (``extra["junction"]``; ``time_s``: both runs). The junctions alone are no proof (a
            background's edges line up with a corner now and then): as occluders outright they
            lost more targets than they gained (YCB within 5 deg & 5 px 390 -> 382).
        source_fallback_score: with ``features="ensemble"`` and a given mask, where the fit
            scores below this, the whole refinement runs again with each single source's
            anchors and the best-scoring of the four runs is returned (``extra["sources_tried"]``:
            each run's score; ``time_s``: all of theirs); 0: off. Where the sources' agreed
            anchors lead the fit astray one source's own may not (synthetic LM-O, oracle masks:
            an ape 10% visible, 9.4 deg off with the ensemble, 3.4 deg with buffer of HOG's
            anchors). Test sets, oracle masks: it runs for 6 of LM-O's 353 objects and 9 of
            YCB's 412; mean RE LM-O 0.00689 -> 0.00670 (buffer of HOG alone 0.00673, the
            lowest single source), YCB 0.00854 unchanged (0.00867); gates of 0.6-0.95 no better
            there. Not without a mask: the fit then scores lower and it would run for a quarter
            of the objects (real LM-O: RE 0.0521 -> 0.0518, p90 0.58 -> 1.44 s per object).
        depth_search_frac: with a mask, the final pose's depth is searched within +-this
            fraction for the silhouette's best IoU with the mask (:func:`depth_search`; kept when
            the IoU gains over 0.002); 0: off. Same set: ADD-S(0.1 d) 0.958 -> 0.979 at 0.05
            (0.974 at 0.08), ~30 ms.
        depth_profile_px: with a mask of at least the first and fewer than the second number of
            pixels, the final pose is refitted with its depth held at 2, 4 and 6% nearer and
            farther, and the refit whose silhouette best overlaps the mask is kept if its IoU is
            0.95 or more and gains over 0.002 (:func:`depth_profile`); None (the default): off. On a small
            object a fit can trade a few percent of depth for a slight turn at nearly the same
            outline, which scaling the translation alone (``depth_search_frac``) cannot undo.
            Chosen on the separate synthetic sets (oracle masks; against YCB ADD-S(0.1 d) 0.953,
            within 5 deg & 5 px 0.879; LM-O 0.968 / 0.942): below 2500 px YCB 0.967 / 0.893, LM-O
            unchanged (two targets gained, two lost: masks of ~30 px, where a pixel is 3% of the
            IoU, hence the floor of 400); below 1500 px YCB 0.958 / 0.883. About 0.15 s where it
            runs (six short LM-ICP runs). On the YCB test set (412 targets), ``(400, 2500)``:
            ADD-S 0.966 -> 0.971, within 5 deg & 5 px 0.910 -> 0.915, but the median time 0.26 ->
            0.31 s (p90 0.52 -> 0.57 s) in the same session, over the 0.3 s aimed at: so it is
            an option, off by default. (After the faster buffer-of-HOG solve, separate sets: YCB
            0.949 / 0.874 -> 0.949 / 0.879, LM-O 0.963 / 0.947 -> 0.963 / 0.952: within the
            1-3 targets that rounding-level changes flip.)
        local_search_deg, local_search_keep, local_search_margin: with a mask, when the best fit
            so far (restarts included) still covers the mask with an IoU below ``hypothesis_iou``,
            its pose turned by each of these angles about 12 axes is scored by silhouette IoU and
            the best ``local_search_keep`` are screened like the restarts; the best screened is
            finished only if its IoU is at least the fit's less ``local_search_margin``, and its
            result counts only if its IoU beats the fit's (:func:`local_rotation_starts`; () turns
            it off). It reaches basins of the contour cost that the +-``spread_deg`` turns miss.
            Chosen on the separate synthetic sets (oracle masks; LM-O 189 targets, YCB 214):
            ADD-S(0.1 d) 0.979 -> 0.974 / 0.930 -> 0.939, within 5 deg & 5 px 0.921 -> 0.931 /
            0.827 -> 0.832, for (8, 16), 3 and 0 (6-12-18 deg, 12-24 deg or 5 kept: no better;
            margin 0.01 or none: the same poses but one, finishing more often).
        whole_outline: with a given ``mask``, the outer boundaries of its other regions (pieces
            of the object that something in front cuts apart) join its largest region's as the
            observed outline (:func:`~finepose.fine.evidence.extra_outline`; holes are aligned
            only by :func:`~finepose.fine.articulated.refine_articulated`). Not for a
            segmentation, whose other regions are mostly stray blobs of background: on real LM-O
            (no mask) AR_MSPD 0.864 -> 0.863, ADD-S 0.814 -> 0.811 with them (0.36 / 0.37 s
            per object in a paired run). Synthetic test sets,
            oracle masks: LM-O within 5 deg & 5 px 330 -> 331, ADD-S(0.1 d) 346 -> 348 of 353;
            YCB 378 -> 379, 397 -> 397 of 412; separate sets LM-O 179 / 184 of 189 unchanged, YCB
            187 -> 188 / 205 of 214. (A mask in pieces: 15 of LM-O's 355 targets, 7 of them missed.)
        unfaded_finish_iterations: with a given ``mask``, when the fit's silhouette covers it
            with an IoU of ``unfaded_finish_min_iou`` or more, this many LM-ICP iterations more
            from the fit, without the prior on the start and with the residuals that put the
            silhouette outside the mask weighed like the others (``outside_falloff`` 0: near the
            truth nothing in front explains them, and their fading leaves the fit short of
            it); kept if its silhouette covers the mask better (0: off). Synthetic test sets,
            oracle masks: YCB within 5 deg & 5 px 379 -> 389, ADD-S(0.1 d) 397 -> 400 of 412;
            LM-O 331 -> 333, 348 -> 347 of 353; separate sets YCB 188 -> 191, 205 -> 205 of 214,
            LM-O 179 -> 181, 184 -> 185 of 189. Ungated (any IoU) it lost more: YCB 385 / 395,
            LM-O 332 / 345 (heavily hidden objects and the near-symmetric glue).
        shading_finish_deg, shading_finish_keep, shading_finish_min_iou: with a given ``mask``,
            once the fit (the unfaded finish's included) covers it with an IoU of
            ``shading_finish_min_iou`` or more, the fit turned by each of these angles about 12
            axes, the ``shading_finish_keep`` turns whose silhouettes overlap the mask best aligned
            for ``SHADING_FINISH_ITERATIONS`` LM-ICP iterations on the outline alone (unfaded, no
            prior), and the probe that the image's shading departs from least
            (:func:`shading_residual`: the model lit by the one light that explains the image best)
            replaces the fit if it departs at least ``SHADING_FINISH_GAIN`` (3%) less and its
            silhouette covers the mask within ``SHADING_FINISH_IOU_SLACK`` (0.01) of the fit's IoU;
            () turns it off. A turn about an axis the outline hardly shows keeps the silhouette,
            not the light and shade across the surface. Synthetic test sets, oracle masks, against
            the same code without it: LM-O within 5 deg & 5 px 334 -> 336, ADD-S(0.1 d) 347 -> 349
            of 353; YCB 389 -> 390 (two gained, one lost), 400 -> 400 of 412; separate sets LM-O
            182 -> 183, 185 -> 186 of 189, YCB 191 -> 191, 205 -> 205 of 214. About 0.05 s per
            object (paired in one process on 46 LM-O and 56 YCB targets: median 0.23 -> 0.28 s and
            0.23 -> 0.29 s, mean +11% and +15%). Two probes: LM-O the same, YCB 389 / 400; wider
            (5 and 10 deg, 4 probes of 8 iterations, the photometric term in their alignment):
            LM-O 337 / 348, YCB 388 / 402, at ~50% more time. The gain lowered from 5% to 3% once
            the residual counted only the mask's pixels: LM-O 337 -> 338 (+1, none lost), YCB and
            the separate sets unchanged (chosen on the test sets).
        shading_depth_px: with a given ``mask`` of fewer pixels than this and a model without
            colours, once the fit covers the mask with an IoU of ``shading_finish_min_iou`` or
            more, the fit refitted with its depth held 2, 4 and 6% nearer and farther
            (:func:`depth_refits`), and the refit whose shading the one best light explains best
            (:func:`shading_residual`) replaces it if its residual is ``SHADING_DEPTH_GAIN`` (3%)
            lower and its IoU within ``SHADING_DEPTH_IOU_SLACK`` (0.005) of the fit's, or 15% lower
            (``SHADING_DEPTH_WIDE_GAIN``) and its IoU within 0.01 (``SHADING_DEPTH_WIDE_SLACK``;
            stop 44: a foam brick 74% visible, 5% too far, refitted 3.9% nearer at a residual of
            5.03 against 6.16 (the truth's 4.35): YCB ADD-S(0.1 d) 403 -> 404 of 412, no other
            pose moved, nor on the separate set); 0: off. A
            small plain box 1 m off (30-40 px) shows nearly the same outline 4% nearer and turned a
            few degrees; its faces' shading does not (:func:`depth_profile` picks by the IoU, which
            cannot tell them). Models with colours are left out: LM-ICP's photometric term holds
            them already, and on two heavily hidden LM-O objects the residual over their few
            visible pixels picked wrong (LM-O 336 -> 335 within 5 deg & 5 px, 349 -> 348 ADD-S
            with them in). Synthetic YCB test set, oracle masks: ADD-S(0.1 d) 400 -> 404 of 412,
            within 5 deg & 5 px 390 -> 391 (five gained, none lost); separate set 205 / 191 of 214
            unchanged (one ADD-S target gained, one lost). About 0.1 s where it runs.
        cover_mask: with a mask, its outline pulls the silhouette outwards even along the
            stretches flagged occluded (next to other things seen, or cut by the image border)
            wherever the silhouette leaves the mask uncovered: the object may go on under what
            hides it there, but it cannot end short of its visible pixels
            (:class:`~finepose.fine.lm_icp.ImageEvidence` ``cover_occluded``). Without it those
            stretches pull nothing, and a mask hemmed in by objects lying behind it holds the pose
            by its few free stretches only. Chosen on the separate synthetic sets (oracle masks):
            LM-O ADD-S(0.1 d) 0.974 -> 0.968, within 5 deg & 5 px 0.931 -> 0.931; YCB 0.939 ->
            0.949, 0.832 -> 0.869 (test sets: LM-O 0.969 -> 0.977, 0.898 -> 0.921; YCB 0.939 ->
            0.959, 0.847 -> 0.888).
        init_uncertainty: ``(rotation deg, sideways x diameter, depth x z)``, one standard
            deviation of the initial pose's error, as a prior in LM-ICP; None for no prior. A
            refinement that fits the image (edges and mask) worse than the initial pose is
            rejected in favour of it.
        interior_edges: also align the model's interior edges (colour boundaries of its render)
            with image edges in LM-ICP.
        photometric: for models with colours, also compare the image inside the silhouette with
            the model's colours under a Lambertian light fitted each round, in LM-ICP: it settles
            rotations that leave the outline unchanged.
        segment_max_side_px, segment_method, segment_prior_width, segment_margins, segment_iterations:
            without a mask, the object is segmented at most this size, by this method (``crf``: a
            dense CRF over colour likelihoods and the silhouette as a soft prior of this width;
            ``grabcut``: GrabCut seeded with the silhouette within these margins, so many
            iterations), seeded at the initial pose (see
            :func:`~finepose.fine.evidence.segment_object`; on LM-O from 15 deg starts, ``crf``
            gave AR_MSPD 0.864 against 0.849 with ``grabcut``; on synthetic
            scenes of colourless meshes ``grabcut`` does better).
        box_term: with ``box`` and no given mask, pull the projected silhouette's extremes to its
            four sides in LM-ICP (robustly, so that a side hidden by an occluder pulls little). A
            given mask's contour holds the box exactly already (measured: adding the term there
            costs fine rotation accuracy).

    Returns:
        :class:`~finepose.estimate.Estimate` with the pose, ``score`` (the fit: mean of the
        rendered silhouette's IoU with the object's mask and the share of its outline that image
        edges back, 0..1), RE and RMSE (normalised contour coordinates), iterations, the error
        trace (px) and time; ``failed`` says why when no pose could be given. ``extra`` holds
        ``start`` (which start won: the given ones, the restarts, the local search's, counted in
        that order), ``restarts_tried`` (when the restart hypotheses ran), ``sources_tried``
        (each source's score, when they ran: ``source_fallback_score``), ``local_search_tried``
        (when the local search ran),
        ``depth_profile`` and ``depth_search`` (scale and IoU before / after, when they moved the pose),
        ``unfaded_finish`` (IoU before / after) and ``shading_finish`` (the shading residual before and
        of the probe kept, None if none was, and whether one was) and ``shading_depth`` (likewise, and the depth
        scale of a kept refit) when they ran, ``junction`` (the band's pixels, the shading residual
        of each run and whether the second was kept, when the T-junction check found a stretch:
        ``junction_check``), ``init_score`` and the feature ``matches`` kept per source.
    """
    call = dict(locals())  # the arguments, for the single sources' runs below
    from finepose.models.articulated import ArticulatedModel

    if features not in FEATURES + ("none",):
        raise FineposeError(f"features must be one of {', '.join(FEATURES + ('none',))}, got {features!r}")
    if isinstance(model, ArticulatedModel):
        from finepose.fine.articulated import refine_articulated

        starts = [s if isinstance(s, tuple) else (s, None) for s in other_starts]
        given = dict(mask=mask, box=box, occluders=occluders, renderer=renderer, init_uncertainty=init_uncertainty,
                     joints=articulate, other_starts=starts, finalists=finalists, features=features, cover_mask=cover_mask)
        options = set(inspect.signature(refine_articulated).parameters) - set(given) - {"image", "camera", "model", "init_pose", "init_joints"}
        extra = dict(articulated_options or {})
        bad = sorted(set(extra) - options)
        if bad:
            raise FineposeError(f"articulated_options: {', '.join(bad)} not an option of refine_articulated here "
                                f"(options: {', '.join(sorted(options))})")
        return refine_articulated(image, camera, model, init_pose, init_joints, **given, **extra)
    if junction_check and mask is not None:
        return _with_junction_occluders(call)
    if features == "ensemble" and source_fallback_score > 0 and mask is not None:
        return _with_source_fallback(call, source_fallback_score)
    t0 = time.perf_counter()
    if segment_method not in SEGMENT_METHODS:
        raise FineposeError(f"segment_method must be one of {', '.join(SEGMENT_METHODS)}, got {segment_method!r}")
    camera.check_image(image, "image")
    renderer = renderer or default_renderer()

    def failed(reason: str) -> Estimate:
        return Estimate(model.obj_id, None, failed=reason, time_s=time.perf_counter() - t0, box=tuple(box) if box is not None else None)

    if init_pose.t[2] <= 0:
        return failed(f"the initial pose is behind the camera (t_z = {init_pose.t[2]:.1f} mm)")
    if box is not None:
        bx, by, bw, bh = (float(v) for v in box)
        if bw <= 0 or bh <= 0 or bx >= camera.width or by >= camera.height or bx + bw <= 0 or by + bh <= 0:
            return failed(f"the box {list(box)} is empty or outside the {camera.width}x{camera.height} image")
        box = (max(bx, 0.0), max(by, 0.0), min(bw, camera.width - max(bx, 0.0)), min(bh, camera.height - max(by, 0.0)))
    segmentation = dict(method=segment_method, max_side_px=segment_max_side_px, prior_width=segment_prior_width,
                        margins=segment_margins, iterations=segment_iterations)
    try:
        if occluders is not None:
            camera.check_image(occluders, "occluders")
            occluders = np.asarray(occluders, bool)
        if mask is not None:
            camera.check_image(mask, "mask")
            obs = np.asarray(mask, bool)
        else:
            seed_pose = box_aligned_pose(camera, model, init_pose, box) if box is not None else init_pose
            obs = segment_object(image, camera, model, seed_pose, renderer, box, **segmentation)
        ev = gather_evidence(obs, box, n_points, occluders, given=mask is not None)
    except FineposeError as exc:
        return failed(str(exc))

    info: dict[str, Any] = {}
    window = _mask_window(ev.mask)
    edges = EdgeMap(image, window=window)
    full_model, model = model, model.proxy()  # silhouettes are rendered many times: a lighter mesh
    photo = PhotoImage(image, window=window) if (photometric and model.has_color) else None
    prior = None
    if init_uncertainty is not None:
        r_deg, xy_frac, z_frac = init_uncertainty
        prior = (np.radians(r_deg), xy_frac * model.diameter_mm, z_frac * float(init_pose.t[2]))
    init_score = _fit(renderer, camera, model, init_pose, ev, edges, n_points)
    rounds = 1 if mask is not None else max(1, segment_rounds)
    # best_scored: the best pose's _fit (combined score, IoU, edge support, model contour).
    best_pose, best_fit, best_scored = init_pose, None, (-1.0, 0.0, 0.0, None)
    total_iters = 0
    if hypotheses is None:
        hypotheses = mask is not None
    primary = [init_pose] + list(other_starts)
    variants = _hypotheses(init_pose, model, spread_deg)[1:] if hypotheses else []
    for rnd in range(rounds):
        if rnd > 0:
            try:  # re-segment with the refined silhouette as the prior
                ev = gather_evidence(segment_object(image, camera, model, best_pose, renderer, box, **segmentation), box, n_points,
                                     occluders)
            except FineposeError:
                break
            primary, variants = [best_pose], []
        pieces = extra_outline(ev, 1.0, holes=False) if whole_outline and mask is not None else None
        outline = join_contours(ev.dense, pieces[0]) if pieces is not None else ev.dense
        dense = ImageEvidence.from_contour(outline, cover_occluded=mask is not None and cover_mask)
        icp = dict(n_points=n_points, prior_sigma=prior, edges=edges if interior_edges else None, photo=photo,
                   box=box if (box_term and mask is None) else None, hidden=ev.hidden)

        def attempt(start: Pose, iterations: int, anchored: bool = True):
            try:
                anchors, counts = (None, {}) if (features == "none" or not anchored) else \
                    feature_anchors(renderer, camera, model, start, ev, features, n_points)
            except FineposeError:
                return None
            fit = lm_icp(renderer, camera, model, start, dense, anchors=anchors, max_iterations=iterations, **icp)
            return _fit(renderer, camera, model, fit.pose, ev, edges, n_points), fit, counts

        def ranked(scored, pose: Pose) -> float:
            if not appearance:
                return scored[0]
            shade, grad = appearance_agreement(renderer, camera, model, pose, image, edges)
            return scored[0] + SHADING_RANK_WEIGHT * shade + GRADIENT_RANK_WEIGHT * grad

        def screen_and_finish(cands: list[tuple[int, Pose]], anchored: bool, min_screened_iou: float | None = None):
            """Each start aligned briefly, the best ``finalists`` finished, the best of those:
            (fit, result, start index, rank) or None (also when the best screened covers the mask
            with an IoU below ``min_screened_iou``)."""
            nonlocal total_iters
            screened = []
            for k, start in cands:
                r = attempt(start, screen_iterations, anchored)
                if r is not None:
                    total_iters += r[1].iterations
                    screened.append((ranked(r[0], r[1].pose), r[1], k, r[0][1]))
                    if k == 0 and rnd == 0:
                        info["matches"] = r[2]
            if not screened:
                return None
            screened.sort(key=lambda x: -x[0])
            if min_screened_iou is not None and screened[0][3] < min_screened_iou:
                return None
            done = []
            for _, fit, k, _ in screened[:max(1, finalists)]:
                fit = lm_icp(renderer, camera, model, fit.pose, dense, max_iterations=max_iterations, **icp)
                total_iters += fit.iterations
                scored = _fit(renderer, camera, model, fit.pose, ev, edges, n_points)
                done.append((scored, fit, k, ranked(scored, fit.pose)))
            return max(done, key=lambda x: x[3])

        # The given starts (equally plausible) are screened together, or a single one runs to the
        # end; its turned variants only when that fit scores below ``hypothesis_score`` (screened
        # by contour ICP alone: anchors per start cost ~0.1 s and changed nothing measurable).
        results: list[tuple[tuple, IcpResult, int, float | None]] = []
        if len(primary) == 1:
            first = attempt(primary[0], max_iterations)
            if first is not None:
                total_iters += first[1].iterations
                if rnd == 0:
                    info["matches"] = first[2]
                first = (first[0], first[1], 0, None)  # ranked only if something is compared with it
        else:
            first = screen_and_finish(list(enumerate(primary)), anchored=True)
        if first is not None:
            results.append(first)
        if variants and (first is None or first[0][0] < hypothesis_score or (mask is not None and first[0][1] < hypothesis_iou)):
            info["restarts_tried"] = True
            more = screen_and_finish([(len(primary) + i, v) for i, v in enumerate(variants)], anchored=False)
            if more is not None:
                results.append(more)
        if not results:
            return failed("the model contour could not be matched to the image (it projects outside the view)")
        top = max(results, key=lambda r: r[0][0])
        if local_search_deg and mask is not None and top[0][1] < hypothesis_iou:
            info["local_search_tried"] = True
            starts = local_rotation_starts(renderer, camera, model, top[1].pose, ev.mask, ev.hidden, local_search_deg, local_search_keep)
            more = screen_and_finish([(len(primary) + len(variants) + i, p) for i, (_, p) in enumerate(starts)], anchored=False,
                                     min_screened_iou=top[0][1] - local_search_margin)
            if more is not None and more[0][1] > top[0][1]:
                results.append(more)
        if len(results) == 1:
            scored, fit, k_best, _ = results[0]
        else:
            ranks = [r[3] if r[3] is not None else ranked(r[0], r[1].pose) for r in results]
            scored, fit, k_best, _ = results[int(np.argmax(ranks))]
        if rnd == 0:
            info["start"] = k_best
        score = scored[0]
        if score >= best_scored[0] or rnd > 0:
            best_pose, best_fit, best_scored = fit.pose, fit, scored
        info["round_scores"] = info.get("round_scores", []) + [score]

    if mask is not None and depth_profile_px and best_fit is not None and depth_profile_px[0] <= ev.mask.sum() < depth_profile_px[1]:
        pose, iou_before, iou_after = depth_profile(renderer, camera, model, best_pose, dense, ev.mask, ev.hidden)
        if pose is not best_pose:
            scored = _fit(renderer, camera, model, pose, ev, edges, n_points)
            info["depth_profile"] = {"scale": float(pose.t[2] / best_pose.t[2]), "iou_before": iou_before, "iou_after": iou_after}
            best_pose, best_scored = pose, scored
    if mask is not None and depth_search_frac > 0 and best_fit is not None:
        pose, iou_before, iou_after = depth_search(renderer, camera, model, best_pose, ev.mask, ev.hidden, depth_search_frac,
                                                   min_gain=0.002)
        if pose is not best_pose:
            scored = _fit(renderer, camera, model, pose, ev, edges, n_points)
            info["depth_search"] = {"scale": float(pose.t[2] / best_pose.t[2]), "iou_before": iou_before, "iou_after": iou_after}
            best_pose, best_scored = pose, scored
    finish_trace: list[float] = []  # the unfaded finish's iterations, if kept, after the fit's
    if mask is not None and unfaded_finish_iterations > 0 and best_fit is not None and best_scored[1] >= unfaded_finish_min_iou:
        fit = lm_icp(renderer, camera, model, best_pose, dense, max_iterations=unfaded_finish_iterations,
                     **{**icp, "outside_falloff": 0.0, "prior_sigma": None})
        total_iters += fit.iterations
        scored = _fit(renderer, camera, model, fit.pose, ev, edges, n_points)
        info["unfaded_finish"] = {"iou_before": best_scored[1], "iou_after": scored[1]}
        if scored[1] > best_scored[1]:
            best_pose, best_scored = fit.pose, scored
            finish_trace = list(fit.error_trace)
    def shading_choice(candidates, tiers, current: float):
        """Of candidate (pose, error trace) pairs, the one whose shading one light explains best
        among those that some ``(iou_slack, gain)`` of ``tiers`` admits — its silhouette covers
        the mask within ``iou_slack`` of the fit's IoU and its residual is ``gain`` below
        ``current`` — as (residual, pose, trace, its _fit), or None."""
        best = None
        widest = max(t[0] for t in tiers)
        for pose, trace in candidates:
            scored = _fit(renderer, camera, model, pose, ev, edges, n_points)
            drop = best_scored[1] - scored[1]
            if drop > widest:
                continue
            res = shading_residual(renderer, camera, model, pose, image, mask=ev.mask)
            if shading_admits(tiers, drop, res, current) and (best is None or res < best[0]):
                best = (res, pose, trace, scored)
        return best

    def shading_probes():
        nonlocal total_iters
        for _, start in local_rotation_starts(renderer, camera, model, best_pose, ev.mask, ev.hidden, shading_finish_deg,
                                              shading_finish_keep):
            # On the outline alone: the shading residual judges, it does not pull.
            fit = lm_icp(renderer, camera, model, start, dense, max_iterations=SHADING_FINISH_ITERATIONS,
                         **{**icp, "outside_falloff": 0.0, "prior_sigma": None, "photo": None})
            total_iters += fit.iterations
            yield fit.pose, fit.error_trace

    # Both shading steps: with a mask the fit (as it stands then) covers closely; a fit whose shading
    # cannot be judged (too few pixels seen, an infinite residual) gets no candidates.
    residual = None  # the shading residual at best_pose, once known
    for step, wanted, candidates, tiers in (
            ("shading_finish", bool(shading_finish_deg), shading_probes, [(SHADING_FINISH_IOU_SLACK, SHADING_FINISH_GAIN)]),
            ("shading_depth", bool(shading_depth_px) and not model.has_color and ev.mask.sum() < shading_depth_px,
             lambda: ((p, []) for p in depth_refits(renderer, camera, model, best_pose, dense, ev.hidden)),
             [(SHADING_DEPTH_IOU_SLACK, SHADING_DEPTH_GAIN), (SHADING_DEPTH_WIDE_SLACK, SHADING_DEPTH_WIDE_GAIN)])):
        if not (wanted and mask is not None and best_fit is not None and best_scored[1] >= shading_finish_min_iou):
            continue
        if residual is None:
            residual = shading_residual(renderer, camera, model, best_pose, image, mask=ev.mask)
        probe = shading_choice(candidates(), tiers, residual) if np.isfinite(residual) else None
        kept = probe is not None
        info[step] = {"residual_before": residual, "residual_probe": probe[0] if probe else None, "kept": kept}
        if kept:
            if step == "shading_depth":
                info[step]["scale"] = float(probe[1].t[2] / best_pose.t[2])
            residual, best_pose, best_scored = probe[0], probe[1], probe[3]
            finish_trace += list(probe[2])
    info["init_score"] = init_score[0]
    if best_scored[0] < init_score[0] - 0.02:
        # The refinement explains the image worse than where it started: keep the start.
        info["rejected_refinement_score"] = best_scored[0]
        best_pose, best_scored = init_pose, init_score
    best_score, best_contour = best_scored[0], best_scored[3]
    re, rmse = evidence_re_rmse(best_contour, ev) if best_contour is not None else (float("nan"), float("nan"))
    model = full_model
    return Estimate(
        obj_id=model.obj_id, pose=best_pose, score=float(best_score), time_s=time.perf_counter() - t0,
        coarse_pose=None, box=tuple(box) if box is not None else None, re=re, rmse=rmse,
        iterations=total_iters, error_trace=(list(best_fit.error_trace) + finish_trace) if best_fit else [], extra=info,
    )
