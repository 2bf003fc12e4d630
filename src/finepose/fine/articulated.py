"""Articulated fine alignment (thesis §3.2.3, eq. 3.8-3.10): LM-ICP over the global pose and the
joint values together. A contour point of link ``l`` moves with the global pose and with every
joint between the root and ``l``: ``x = exp(w) R (T_l(q) p) + t + v``; joint values stay within
their limits (bounded least squares).

Each round renders every link at the current estimate into one frame (mutual occlusion, the link
of every silhouette pixel known), takes the silhouette contour with each point's link and
link-frame 3D point (and its holes' outlines, each paired with the mask's hole it overlaps),
matches it to the observed outline both ways (oriented nearest points; the mask's other pieces
count too), and solves for the update with the correspondences fixed (Huber-robust point-to-line distances, a
prior on the initial pose). At the start, the shape features (bhog, shape context, chamfer, as for
rigid objects) match the whole contours and PROSAC keeps, link by link, the matches one rigid pose
of that link explains: these anchors guide the first rounds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.fine.evidence import MIN_LOOP_AREA_PX, extra_outline, gather_evidence, segment_object
from finepose.fine.lm_icp import ImageEvidence, project_with_jacobian
from finepose.fine.refine import render_shading_agreement, window_iou
from finepose.geometry.camera import Camera
from finepose.geometry.pose import (Pose, rotation_exp, rotation_log, skew, so3_left_jacobian, so3_left_jacobian_inverse,
                                     turns_about_camera_axes)
from finepose.geometry.projection import backproject
from finepose.models.articulated import ArticulatedModel
from finepose.render.contour import (Contour, _oriented, _outer_boundary, closed_length, join_contours, mask_boundaries,
                                     pixel_values, resample_closed, tangent_angles)
from finepose.render.renderer import RenderResult, Renderer, default_renderer, points_window

# The segmentation without a mask: GrabCut with wide seed margins, because the seed silhouette is
# off in shape too (the links move with their joints). Measured on the synthetic articulated
# scenes, 30 images: success 0.26, against 0.12 with the CRF segmentation of rigid objects.
SEGMENTATION = dict(method="grabcut", margins=(0.12, 0.18), iterations=4)

# Observed hole j's points are matched in a copy of the image plane shifted j + 1 times this (px),
# where only the model hole paired with it lies (:func:`_pair_holes`).
_HOLE_LIFT = np.array([1e5, 0.0])


def render_articulated(renderer: Renderer, camera: Camera, model: ArticulatedModel, pose: Pose, q: Mapping[str, float],
                       **kwargs) -> tuple[RenderResult, list[str]]:
    """Every link at ``pose`` and configuration ``q`` in one frame; instance ``i + 1`` in the mask is
    link ``names[i]``. ``kwargs`` go to :meth:`Renderer.render` (``rgb=True`` etc.)."""
    objs, names = _posed_links(model, pose, q)
    return renderer.render(camera, objs, **kwargs), names


def _posed_links(model: ArticulatedModel, pose: Pose, q: Mapping[str, float]) -> tuple[list, list[str]]:
    """(link model, camera pose) of every link with geometry, and the links' names."""
    parts = model.posed_links(q)
    return [(m, pose @ Pose(T[:3, :3], T[:3, 3])) for _, m, T in parts], [lk for lk, _, _ in parts]


def render_articulated_window(renderer: Renderer, camera: Camera, model: ArticulatedModel, pose: Pose,
                              q: Mapping[str, float], margin_px: int = 2,
                              **kwargs) -> tuple[RenderResult, list[str], tuple[int, int]]:
    """:func:`render_articulated` on the smallest window of the image that holds the silhouette
    (clipped to the image), and the window's top-left pixel ``(x0, y0)``: window pixel ``(u, v)``
    is image pixel ``(u + x0, v + y0)``. The same pixels as the full frame's there, at a fraction
    of the cost (a 145 x 45 px ruler: 1.2 against 8.5 ms a render, most of it reading the frame
    back)."""
    objs, names = _posed_links(model, pose, q)
    pts = np.vstack([p.apply(m.vertices) for m, p in objs])
    x0, y0, x1, y1 = points_window(camera, pts, renderer.near_far[0], margin_px)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, camera.width), min(y1, camera.height)
    if x1 <= x0 or y1 <= y0:
        return RenderResult(mask=np.zeros((1, 1), np.int32), depth=np.zeros((1, 1), np.float32)), names, (0, 0)
    return renderer.render(camera.window(x0, y0, x1 - x0, y1 - y0), objs, **kwargs), names, (x0, y0)


@dataclass
class LinkContour:
    """The articulated silhouette's contour: ``points`` (N, 2) px, ``tangents`` (N,), ``link`` (N,)
    index into the model's ``links``, ``p_link`` (N, 3) the surface point behind each contour point
    in its link's frame, ``outside`` (N,) off the image, ``loop`` (N,) 0 on the outer boundary and
    ``k`` on the silhouette's ``k``-th hole (points of a loop consecutive, the outer one first)."""

    points: np.ndarray
    tangents: np.ndarray
    link: np.ndarray
    p_link: np.ndarray
    outside: np.ndarray
    loop: np.ndarray

    def outer(self) -> "LinkContour":
        """The outer boundary alone."""
        n = int(np.count_nonzero(self.loop == 0))
        return LinkContour(*(getattr(self, f)[:n] for f in ("points", "tangents", "link", "p_link", "outside", "loop")))


def articulated_contour(renderer: Renderer, camera: Camera, model: ArticulatedModel, pose: Pose, q: Mapping[str, float],
                        n_points: int = 200, holes: bool = False) -> LinkContour:
    """The silhouette contour at (``pose``, ``q``): ``n_points`` along its outer boundary, and with
    ``holes`` also the boundaries of its holes (:func:`~finepose.render.contour.mask_boundaries`)
    at the same spacing."""
    res, names, (x0, y0) = render_articulated_window(renderer, camera, model, pose, q)
    sil = res.mask > 0
    if not sil.any():
        raise FineposeError(f"model {model.name}: projects to nothing at this pose")
    if holes:  # one trace for the outer boundary and the holes
        outer, _, inner = mask_boundaries(sil, MIN_LOOP_AREA_PX, f"model {model.name}")
    else:
        outer, inner = _oriented(_outer_boundary(sil, f"model {model.name}")), []
    loops = [outer] + inner
    T = model.link_transforms(q)
    Ti = [np.linalg.inv(T[lk]) for lk in model.links]
    spacing = max(closed_length(outer), 1e-9) / n_points
    parts = []
    for k, boundary in enumerate(loops):
        inst = res.mask[boundary[:, 1], boundary[:, 0]] - 1
        z = res.depth[boundary[:, 1], boundary[:, 0]].astype(np.float64)
        uv = boundary + np.array([x0 + 0.5, y0 + 0.5])
        p_model = (backproject(uv, z, camera.K) - pose.t) @ pose.R
        link_idx = np.array([model.links.index(names[i]) for i in inst])
        p_link = np.empty_like(p_model)
        for li in np.unique(link_idx):
            sel = link_idx == li
            p_link[sel] = p_model[sel] @ Ti[li][:3, :3].T + Ti[li][:3, 3]
        n = n_points if k == 0 else max(8, int(round(closed_length(uv) / spacing)))
        pts, p3, lf = resample_closed(uv, n, p_link, link_idx.astype(np.float64)[:, None])
        # Resampling interpolates between neighbours: a point between two links takes the nearer one's.
        parts.append((pts, tangent_angles(pts, 2), np.rint(lf[:, 0]).astype(int), p3, np.full(n, k)))
    pts, tang, lf, p3, loop = (np.concatenate(a) for a in zip(*parts))
    x, y = pts[:, 0], pts[:, 1]
    outside = (x < 0.5) | (y < 0.5) | (x > camera.width - 0.5) | (y > camera.height - 0.5)
    return LinkContour(pts, tang, lf, p3, outside, loop)


@dataclass
class _Outline:
    """The observed outline an alignment matches, built once per evidence: the evidence's outer
    contour and, with ``whole``, the rest of its mask's outline (the outer boundaries of its other
    regions and the holes of the largest: :func:`~finepose.fine.evidence.extra_outline`), joined.
    ``dense`` (a point per pixel of length) takes the model's points: its points are lifted by
    ``label x _HOLE_LIFT`` (label 0 on a region's outer boundary, ``j + 1`` on hole
    ``j``), so that a hole's points are found only from the model hole paired with it;
    ``dense_points`` are the unlifted ones. ``sampled`` (at the outer sampled contour's spacing,
    labels ``sampled_label``) pulls the model's points. ``holes``: each hole's dense outline (M, 2),
    for the pairing."""

    dense: ImageEvidence
    dense_points: np.ndarray
    sampled: Contour
    sampled_label: np.ndarray
    holes: list[np.ndarray]


def _observed_outline(ev, whole: bool) -> _Outline:
    """The :class:`_Outline` of the evidence ``ev``."""
    dense, sampled = ev.dense, ev.sampled
    d_lab, s_lab = np.zeros(len(dense.points)), np.zeros(len(sampled.points))
    more_dense = extra_outline(ev, 1.0) if whole else None
    holes = []
    if more_dense is not None:
        more_sampled = extra_outline(ev, closed_length(sampled.points) / len(sampled.points))
        dense, sampled = join_contours(dense, more_dense[0]), join_contours(sampled, more_sampled[0])
        d_lab, s_lab = np.concatenate([d_lab, more_dense[1]]), np.concatenate([s_lab, more_sampled[1]])
        holes = [dense.points[d_lab == j + 1] for j in range(int(d_lab.max()))]
    lifted = Contour(dense.points + d_lab[:, None] * _HOLE_LIFT, dense.tangents, dense.occluded)
    return _Outline(ImageEvidence.from_contour(lifted), dense.points, sampled, s_lab, holes)


def _pair_holes(c: LinkContour, seen: Sequence[np.ndarray], min_iou: float = 0.5) -> np.ndarray:
    """For each hole ``k = 1..K`` of the model contour ``c``, the observed hole it is aligned with
    (index into ``seen``, the observed holes' outlines, each (M, 2) px), or -1: the pairs whose
    regions overlap with an IoU of ``min_iou`` or more, the most overlapping first, each observed hole in one pair at most. Holes come and go
    with the pose (a finger loop crossing the other splits both), and a point matched to an
    unrelated hole's outline pulls the fit off."""
    import cv2

    n = int(c.loop.max())
    pair = np.full(n, -1)
    if n == 0:
        return pair
    model = [c.points[c.loop == k + 1] for k in range(n)]
    scored = []
    for k, a in enumerate(model):
        for j, b in enumerate(seen):
            lo = np.floor(np.minimum(a.min(axis=0), b.min(axis=0))) - 1
            hi = np.ceil(np.maximum(a.max(axis=0), b.max(axis=0))) + 1
            if np.any(np.maximum(a.min(axis=0), b.min(axis=0)) > np.minimum(a.max(axis=0), b.max(axis=0))):
                continue  # boxes apart
            w, h = (hi - lo).astype(int)
            ra, rb = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)
            cv2.fillPoly(ra, [np.rint(a - lo - 0.5).astype(np.int32)], 1)
            cv2.fillPoly(rb, [np.rint(b - lo - 0.5).astype(np.int32)], 1)
            inter, union = np.count_nonzero(ra & rb), np.count_nonzero(ra | rb)
            if union and inter / union >= min_iou:
                scored.append((inter / union, k, j))
    taken = set()
    for _, k, j in sorted(scored, reverse=True):
        if pair[k] < 0 and j not in taken:
            pair[k] = j
            taken.add(j)
    return pair


def _project(camera: Camera, R: np.ndarray, t: np.ndarray, model: ArticulatedModel, q: np.ndarray, link: np.ndarray,
             p_link: np.ndarray) -> np.ndarray:
    """Pixels of link-frame points ``p_link`` (N, 3) of links ``link`` (N,) at the object pose (R, t)
    and joint values ``q``."""
    return camera.project(_model_points(model, q, link, p_link, False)[0] @ R.T + t)


def link_anchors(camera: Camera, model: ArticulatedModel, pose: Pose, q: Mapping[str, float], c: LinkContour, ev,
                 features: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Shape-feature correspondences between the articulated contour ``c`` (at ``pose``, ``q``)
    and the observed contour of the evidence ``ev`` (thesis §3.2.2 per link): the source(s)
    match the whole contours (``bhog``, ``shape-context``, ``chamfer`` or ``ensemble``), then
    PROSAC keeps, link by link, the matches consistent with one rigid pose of that link (each
    link is rigid; the object as a whole is not), and for ``ensemble`` the k-means agreement
    picks among the sources. Returns (link index (K,), link-frame points (K, 3), image points
    (K, 2)), or None with fewer than 4. PROSAC runs without USAC's local optimisation here (on
    synthetic scenes with oracle masks success 0.668 -> 0.664, AR_MSPD 0.929 -> 0.930, 0.67 ->
    0.54 s per object median; on the separate set 0.688 -> 0.680, 0.907 -> 0.912)."""
    from finepose.fine.ensemble import SOURCES, ensemble_matches, prosac_inliers, source_matches
    from finepose.fine.features import Matches

    ip, iang = ev.sampled.points, ev.sampled.tangents
    m_ok, i_ok = ~c.outside, ~ev.sampled.occluded
    if ev.hidden is not None:
        m_ok = m_ok & ~pixel_values(ev.hidden, c.points)
    T = model.link_transforms(q)
    link_pose = [pose @ Pose(T[lk][:3, :3], T[lk][:3, 3]) for lk in model.links]
    kept: dict[str, Matches] = {}
    for name in (SOURCES if features == "ensemble" else (features,)):
        m = source_matches(name, c.points, c.tangents, ip, iang, m_ok, i_ok)
        parts = [prosac_inliers(m.subset(c.link[m.model_idx] == k), c.p_link, ip, camera, link_pose[k], local_optimization=False)
                 for k in range(len(model.links)) if np.any(c.link[m.model_idx] == k)]
        kept[name] = Matches(*(np.concatenate([getattr(p, f) for p in parts]) if parts else np.zeros(0, int)
                               for f in ("model_idx", "image_idx", "quality")))
    final = ensemble_matches(kept, ip, c.points) if features == "ensemble" else kept[features]
    if len(final) < 4:
        return None
    idx = final.model_idx.astype(int)
    return c.link[idx], c.p_link[idx], ip[final.image_idx.astype(int)]


def _apply(pose: Pose, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of ``pose`` updated by ``x = (w rad, v mm, ...)``: ``R' = exp(w) R``, ``t' = t + v``."""
    return rotation_exp(x[:3]) @ pose.R, pose.t + x[3:6]


def silhouette_iou_articulated(renderer: Renderer, camera: Camera, model: ArticulatedModel, pose: Pose,
                               q: Mapping[str, float], mask: np.ndarray, hidden: np.ndarray | None = None) -> float:
    """IoU of the articulated silhouette at (``pose``, ``q``) with an observed mask (H, W); its
    pixels in ``hidden`` (H, W bool, under other things seen) outside the mask do not count."""
    res, _, offset = render_articulated_window(renderer, camera, model, pose, q, margin_px=1)
    return window_iou(res, offset, mask, hidden)


def _model_points(model: ArticulatedModel, q: np.ndarray, link: np.ndarray, p_link: np.ndarray,
                  jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Model-frame positions (N, 3) of link-frame points ``p_link`` of links ``link`` at joint
    values ``q``, and with ``jacobian`` their derivatives by the joint values (N, 3, nq): a revolute
    joint turns every point of the links after it about its axis, a prismatic one slides them."""
    links = model.link_transforms_array(q)
    T = links[link]
    X = np.einsum("nij,nj->ni", T[:, :3, :3], p_link) + T[:, :3, 3]
    if not jacobian:
        return X, None
    moves = model.joint_moves()[:, link]
    dX = np.zeros((len(X), 3, len(model.joints)))
    for jn, (j, frame) in enumerate(zip(model.joints, model.joint_frames_array(links))):
        axis = frame[:3, :3] @ j.axis  # the joint's motion keeps its axis
        sel = moves[jn]
        dX[sel, :, jn] = (X[sel] - frame[:3, 3]) @ skew(axis).T if j.type == "revolute" else axis
    return X, dX


def _round_problem(camera: Camera, model: ArticulatedModel, base_pose: Pose, fixed_q: np.ndarray | None, link, p_link, tgt,
                   nrm, weight, anchors, w_anchor: float, init_pose: Pose, prior: np.ndarray | None):
    """Residuals and their Jacobian for one alignment round over ``x = (w, v[, q])``:
    ``R = exp(w) R0``, ``t = t0 + v`` about ``base_pose``; the joint values ``q`` are variables
    unless ``fixed_q`` holds them. Residuals: ``weight`` x the point-to-line distances (px) of the
    contour correspondences (link, link-frame point) -> (image point, normal), ``w_anchor`` x the
    anchors' reprojection errors (u and v), and the prior on the initial pose."""
    n = len(link)
    if anchors is not None:  # one kinematic and projection pass for both point sets
        link, p_link = np.concatenate([link, anchors[0]]), np.concatenate([p_link, anchors[1]])

    def parts(x: np.ndarray, jac: bool):
        R, t = _apply(base_pose, x[:6])
        q = x[6:] if fixed_q is None else fixed_q
        X, dX = _model_points(model, q, link, p_link, jac and fixed_q is None)
        uv, J, _ = project_with_jacobian(camera, (R, t), X, jac)
        return uv, J, dX, R, t

    def residuals(x: np.ndarray) -> np.ndarray:
        uv, _, _, R, t = parts(x, False)
        d = uv[:n] - tgt
        r = [weight * (d[:, 0] * nrm[:, 0] + d[:, 1] * nrm[:, 1])]
        if anchors is not None:
            r.append(w_anchor * (uv[n:] - anchors[2]).ravel())
        if prior is not None:
            # Prior on the initial pose (not the round's start), on rotation and translation.
            r.append(np.concatenate([rotation_log(R @ init_pose.R.T), t - init_pose.t]) / prior / np.sqrt(2.0))
        return np.concatenate(r)

    def jacobian(x: np.ndarray) -> np.ndarray:
        uv, J, dX, R, t = parts(x, True)
        # Rows (N, 2, len(x)): J is by the left update at (R, t), then the chain to x.
        m = len(J)
        Jt = J[:, :, 3:]
        blocks = [(J[:, :, :3].reshape(-1, 3) @ so3_left_jacobian(x[:3])).reshape(m, 2, 3), Jt]
        if dX is not None:
            JR = (Jt.reshape(-1, 3) @ R).reshape(m, 2, 3)
            blocks.append(JR[:, :, 0, None] * dX[:, None, 0] + JR[:, :, 1, None] * dX[:, None, 1] + JR[:, :, 2, None] * dX[:, None, 2])
        rows = np.concatenate(blocks, axis=2)
        out = [weight[:, None] * (nrm[:, 0, None] * rows[:n, 0] + nrm[:, 1, None] * rows[:n, 1])]
        if anchors is not None:
            out.append(w_anchor * rows[n:].reshape(-1, len(x)))
        if prior is not None:
            Jp = np.zeros((6, len(x)))
            # d log(exp(w) M) / dw = Jl^-1(log(exp(w) M)) Jl(w)
            Jp[:3, :3] = so3_left_jacobian_inverse(rotation_log(R @ init_pose.R.T)) @ so3_left_jacobian(x[:3])
            Jp[3:, 3:6] = np.eye(3)
            out.append(Jp / prior[:, None] / np.sqrt(2.0))
        return np.vstack(out)

    return residuals, jacobian


def _align(image, camera, model, init_pose, q0, ev, renderer, n_points, rounds, init_uncertainty, joints, huber_px,
           rigid_rounds, t0, outside_falloff: float = 2.0, joint_step_deg: float | None = 10.0, features: str = "none",
           anchor_weight: float = 0.2, cover: bool = False, outline: _Outline | None = None) -> Estimate:
    """One alignment from (``init_pose``, ``q0``) on the evidence ``ev`` (see :func:`refine_articulated`);
    ``outline``: ``ev``'s observed outline (:func:`_observed_outline`; None: its outer contour alone)."""
    import cv2

    box = ev.box
    outline = outline or _observed_outline(ev, False)
    dense, sampled, s_lab = outline.dense, outline.sampled, outline.sampled_label
    flagged = sampled.occluded
    holes = bool(outline.holes)

    nq = len(model.joints)
    lo = np.concatenate([np.full(6, -np.inf), [j.lower for j in model.joints]])
    hi = np.concatenate([np.full(6, np.inf), [j.upper for j in model.joints]])
    q_start = model.q_vector(q0)
    revolute = np.array([j.type == "revolute" for j in model.joints], bool)
    prior = None
    if init_uncertainty is not None:
        r_deg, xy_frac, z_frac = init_uncertainty
        d = model.diameter_at(q0)
        prior = np.array([np.radians(r_deg)] * 3 + [xy_frac * d] * 2 + [z_frac * float(init_pose.t[2])])
    pose, qv = init_pose, q_start.copy()
    trace: list[float] = []
    anchors = None
    for rnd in range(rounds):
        free = joints and rnd >= rigid_rounds
        try:
            c = articulated_contour(renderer, camera, model, pose, model.q_dict(qv), n_points, holes=holes)
        except FineposeError:
            break
        if rnd == 0 and features != "none":
            anchors = link_anchors(camera, model, pose, model.q_dict(qv), c.outer(), ev, features)
        span = max(np.ptp(c.points[:, 0]), np.ptp(c.points[:, 1]))
        gate = max(10.0, 0.25 * span)
        # Model -> image: each model contour point to its oriented nearest observed point.
        ok_m = ~c.outside
        if ev.hidden is not None:
            ok_m &= ~pixel_values(ev.hidden, c.points)  # may lie under something in front
        # A model hole is matched only to the observed hole paired with it; an unpaired one (label -1)
        # to nothing.
        m_lab = np.zeros(len(c.points))
        if holes and c.loop.max() > 0:
            pair = _pair_holes(c, outline.holes)[c.loop[c.loop > 0] - 1]
            m_lab[c.loop > 0] = np.where(pair >= 0, pair + 1.0, -1.0)
        ok_m &= m_lab >= 0
        c_lifted = c.points + m_lab[:, None] * _HOLE_LIFT
        mi, _ = dense.match(c_lifted[ok_m], c.tangents[ok_m], gate)
        m_sel = np.nonzero(ok_m)[0][mi >= 0]
        m_tgt = outline.dense_points[mi[mi >= 0]]
        m_nrm = dense.normals[mi[mi >= 0]]
        # Image -> model: each observed point to its nearest model contour point; with ``cover``
        # also the flagged ones outside the silhouette, which may only push it outwards (as in
        # lm_icp: the object may go on under an occluder, not end short of its visible pixels).
        use = ~flagged
        if cover and flagged.any():
            poly = c.outer().points.astype(np.float32).reshape(-1, 1, 2)
            fl = np.nonzero(flagged & (s_lab == 0))[0]
            use[fl] = [cv2.pointPolygonTest(poly, (float(x), float(y)), False) < 0 for x, y in sampled.points[fl]]
        img_pts, img_ang = sampled.points[use], sampled.tangents[use]
        tree = cKDTree(np.column_stack([c_lifted, 8.0 * np.cos(c.tangents), 8.0 * np.sin(c.tangents)]))
        dd, jj = tree.query(np.column_stack([img_pts + s_lab[use][:, None] * _HOLE_LIFT, 8.0 * np.cos(img_ang), 8.0 * np.sin(img_ang)]), distance_upper_bound=gate)
        keep = np.isfinite(dd)
        i_src = jj[keep]
        i_tgt = img_pts[keep]
        i_nrm = np.column_stack([np.sin(img_ang[keep]), -np.cos(img_ang[keep])])
        one_sided = np.concatenate([np.zeros(len(m_sel), bool), flagged[use][keep]])
        link = np.concatenate([c.link[m_sel], c.link[i_src]])
        p_link = np.concatenate([c.p_link[m_sel], c.p_link[i_src]])
        tgt = np.concatenate([m_tgt, i_tgt])
        nrm = np.concatenate([m_nrm, i_nrm])
        if len(tgt) < 8:
            break
        base_pose, base_q = pose, qv.copy()
        # As in lm_icp: a residual that puts the model outside the observed outline (an occluder,
        # or another link in front, explains it) fades beyond the Huber band; one that leaves
        # observed pixels outside the model does not. Positive residuals are the first kind (both
        # directions are measured along the observed outline's outward normal).
        r0 = np.einsum("ij,ij->i", _project(camera, base_pose.R, base_pose.t, model, base_q, link, p_link) - tgt, nrm)
        w_out = np.ones(len(r0))
        band = max(huber_px, 1.5 * 1.4826 * float(np.median(np.abs(r0))))  # the round's inlier band
        far = r0 > band
        w_out[far] = (band / r0[far]) ** (0.5 * outside_falloff)
        w_out[one_sided & (r0 > 0)] = 0.0

        # The anchors (fixed from the start) guide the first rounds; their weight fades as the
        # contour's correspondences, re-found every round, take over.
        w_anchor = np.sqrt(anchor_weight * np.exp(-rnd / 2.0) / len(anchors[0])) if anchors is not None else 0.0

        residuals, jacobian = _round_problem(camera, model, base_pose, base_q if not free else None, link, p_link, tgt, nrm,
                                             w_out / np.sqrt(len(tgt)), anchors if w_anchor else None, w_anchor,
                                             init_pose, prior)

        x0 = np.concatenate([np.zeros(6), base_q])
        bounds = (lo, hi) if free and nq else (lo[:6], hi[:6])
        if free and nq and joint_step_deg:
            # A trust region on the revolute joints: correspondences fixed for the round can pull a
            # thin link through a wrong fold in one step, and the next round's then follow it.
            step = np.where(revolute, np.radians(joint_step_deg), np.inf)
            bounds = (np.concatenate([lo[:6], np.maximum(lo[6:], base_q - step)]),
                      np.concatenate([hi[:6], np.minimum(hi[6:], base_q + step)]))
        if not (free and nq):
            x0 = x0[:6]
        # Strictly inside the bounds, by 1% of their span: least_squares' trust region method
        # truncates a step that runs into a bound, so a joint starting at its limit (closed
        # scissors) holds the whole step, pose included, near zero and the round ends unmoved.
        span = bounds[1] - bounds[0]
        inset = 0.01 * np.where(np.isfinite(span), span, 0.0)
        x0 = np.clip(x0, bounds[0] + inset, bounds[1] - inset)
        sol = least_squares(residuals, x0, jac=jacobian, bounds=bounds, loss="huber", f_scale=huber_px / np.sqrt(len(tgt)), max_nfev=40,
                            x_scale=np.concatenate([[0.05] * 3, [2.0] * 3, [0.1] * (len(x0) - 6)]))
        pose = Pose(*_apply(base_pose, sol.x[:6]))
        if free and nq:
            qv = sol.x[6:]
        r_px = np.abs(np.einsum("ij,ij->i", _project(camera, pose.R, pose.t, model, qv, link, p_link) - tgt, nrm))
        trace.append(float(np.mean(np.minimum(r_px, 3 * huber_px))))
        if rnd >= rigid_rounds + 3 and abs(trace[-2] - trace[-1]) < 0.02:
            break
    q_final = model.q_dict(qv)
    score = silhouette_iou_articulated(renderer, camera, model, pose, q_final, ev.mask, ev.hidden)
    return Estimate(model.obj_id, pose, score=score, time_s=time.perf_counter() - t0, box=tuple(box) if box is not None else None,
                    iterations=len(trace), error_trace=trace, extra={"joints": q_final})


def _posed_centre(model: ArticulatedModel, pose: Pose, q: Mapping[str, float]) -> np.ndarray:
    """The mean of the model's vertices at joint values ``q``, posed: (3,) camera frame, mm."""
    return pose.R @ model.vertices(q).mean(axis=0) + pose.t


def _tilt_polish(image, camera, model, best: Estimate, deg: float, rounds: int, short_args: dict) -> Estimate:
    """``best`` turned by +-``deg`` about the camera's x and y axes (through the posed object's
    centre), each realigned for ``rounds`` rounds on the contour alone; among ``best`` and these,
    of those whose silhouette IoU is within 0.003 of the highest, the one whose rendering's shading
    agrees best with the image (a flat part tilted a few degrees keeps its outline but moves its
    colour pattern)."""
    renderer = short_args["renderer"]
    q = best.extra["joints"]

    def shade(pose, qq):
        res, _, offset = render_articulated_window(renderer, camera, model, pose, qq, margin_px=4, rgb=True)
        return render_shading_agreement(res, offset, image)

    centre = _posed_centre(model, best.pose, q)
    best_shade = shade(best.pose, q)
    # The shape-feature anchors would cost more than the probes themselves and gain nothing here
    # (the turn is small): features "none".
    args = {**short_args, "rounds": rounds, "features": "none"}
    fits = [best]
    for start in turns_about_camera_axes(best.pose, deg, centre):
        est = _align(image, camera, model, start, q, **args)
        if est.ok:
            fits.append(est)
    # The silhouette first (a probe that covers the mask clearly better wins outright), the shading
    # among fits that cover it equally well.
    top = max(f.score for f in fits)
    return max((f for f in fits if f.score >= top - 0.003),
               key=lambda f: best_shade if f is best else shade(f.pose, f.extra["joints"]))


def _centred_start(renderer: Renderer, camera: Camera, model: ArticulatedModel, pose: Pose, q: Mapping[str, float],
                   mask: np.ndarray, hidden: np.ndarray | None, below: float) -> Pose | None:
    """``pose`` shifted parallel to the image so that its silhouette's centroid lands on ``mask``'s
    (at the posed vertices' mean depth), or None when its silhouette IoU with the mask is already
    ``below`` or more (or it projects to nothing)."""
    res, _, (x0, y0) = render_articulated_window(renderer, camera, model, pose, q, margin_px=1)
    if window_iou(res, (x0, y0), mask, hidden) >= below:
        return None
    sil = res.mask > 0
    if not sil.any():
        return None
    ys, xs = np.nonzero(sil)
    my, mx = np.nonzero(mask)
    du, dv = mx.mean() - (xs.mean() + x0), my.mean() - (ys.mean() + y0)
    z = float(_posed_centre(model, pose, q)[2])
    return Pose(pose.R, pose.t + np.array([du * z / camera.K[0, 0], dv * z / camera.K[1, 1], 0.0]))


def refine_articulated(
    image: np.ndarray,
    camera: Camera,
    model: ArticulatedModel,
    init_pose: Pose,
    init_joints: Mapping[str, float] | None = None,
    mask: np.ndarray | None = None,
    box: Sequence[float] | None = None,
    occluders: np.ndarray | None = None,
    renderer: Renderer | None = None,
    n_points: int = 200,
    rounds: int = 12,
    init_uncertainty: tuple[float, float, float] | None = (20.0, 0.15, 0.1),
    joints: bool = True,
    huber_px: float = 2.0,
    rigid_rounds: int = 0,
    tilt_polish_deg: float = 6.0,
    tilt_polish_rounds: int = 1,
    free_finish_rounds: int = 3,
    restart_below: float = 0.95,
    restart_deg: float = 30.0,
    segment_rounds: int = 2,
    outside_falloff: float = 2.0,
    joint_step_deg: float | None = 10.0,
    other_starts: Sequence[tuple[Pose, Mapping[str, float] | None]] = (),
    screen_rounds: int = 4,
    finalists: int = 1,
    features: str = "ensemble",
    anchor_weight: float = 0.2,
    unmasked_features: bool = False,
    cover_mask: bool = True,
    centre_start_below: float = 0.3,
    escape_deg: float = 25.0,
    escape_below: float = 0.95,
    box_cuts_mask: bool = False,
    whole_outline: bool = True,
    unfaded_finish_rounds: int = 3,
) -> Estimate:
    """Recover the pose and joint values of an articulated ``model`` in ``image`` from an initial
    pose and configuration (default: every joint at 0 or mid-range).

    ``mask`` is the object's visible mask if known; otherwise it is segmented with GrabCut seeded by
    the silhouette at the start. ``occluders`` (H, W bool): other things seen in the image, under
    which the object may lie (as in :func:`finepose.fine.refine`). ``joints=False`` keeps the joint values fixed (rigid alignment,
    for comparison). ``init_uncertainty`` is the prior on the initial pose as in
    :func:`finepose.fine.refine`; ``rigid_rounds`` first rounds hold the joints. When the result's
    silhouette IoU with the mask is below ``restart_below``, the alignment restarts with each joint
    in turn moved by +-``restart_deg`` (prismatic: 20% of its range) and the best fit is kept
    (30 deg chosen on a separate synthetic set, joints 20 deg off: 15 / 20 / 30 deg gave success
    0.648 / 0.672 / 0.688). A restart from the start with the joints held for its first 3 rounds
    (stop 26: test scenes 0.709 -> 0.717) was dropped in stop 30: once a joint starting at its
    limit no longer froze the alignment (the bounds inset in :func:`_align`), it changed nothing
    on the separate set and one target each way on the test scenes. ``tilt_polish_deg`` (with a
    mask; 0: off): the result turned by +-that many degrees about the camera's x and y axes, each
    realigned for ``tilt_polish_rounds`` rounds on the contour alone; of the fit and these, among those whose silhouette IoU is within 0.003 of the
    highest, the one whose rendering's shading agrees best with the image (:func:`_tilt_polish`:
    flat parts tilted a few degrees keep their outline but not their colour pattern). On the
    synthetic scenes with oracle masks: separate set 0.728 -> 0.800, test scenes 0.725 -> 0.799
    (ruler 56 -> 69 of 92, scissors 45 -> 48 of 67, laptop 76 -> 78 of 85) at 0.56 s per object
    median; at 4 deg 0.784 / 0.791 (the same cost); a probe kept only at the fit's own IoU (4 deg):
    0.776 / 0.783; 1 / 3 rounds 0.752 / 0.744, the joints held 0.752, 4 rounds with each probe's
    own shape-feature anchors (the first form, stop 26) 0.760 at about twice the cost (4 deg,
    separate set). ``free_finish_rounds`` (with a mask; 0: off): then that many rounds from the
    result without the prior on the initial pose, kept if its silhouette covers the mask at least
    as well. Why: the prior pulls the fit towards the start along the directions the outline
    hardly sees (a flat ruler's tilt traded against its folds), and at the start's 15 deg it
    holds a good fit a few degrees short; dropping it from the start instead loses fits that run
    off (separate set 0.784 -> 0.768). Synthetic scenes, oracle masks: separate set 0.784 ->
    0.832 (2 / 3 / 6 rounds: 0.808 / 0.832 / 0.808), test scenes 0.803 -> 0.852; with the tilt
    probes realigned for 1 round instead of 2 (the finish refines the chosen one): separate set
    0.824, test scenes **0.865** (211 of 244, none lost); the four rounds the probes save pay for
    the finish's three (median 0.56 and 0.63 s per object in two runs against 0.55 s without the
    finish, same session: at the edge of the 0.6 s aimed at). Each round is a
    bounded least-squares problem solved with its analytic Jacobian (pose on the left, joints
    through the kinematic chain).
    Returns an :class:`Estimate` whose ``extra["joints"]`` holds the joint values (rad / mm) and
    ``score`` the silhouette IoU with the object's mask. ``outside_falloff``: residuals that put the
    model outside the observed outline fade beyond the Huber band as in
    :func:`~finepose.fine.lm_icp.lm_icp` (0: both sides alike). ``joint_step_deg``: each alignment
    round moves a revolute joint at most this far (None: only its limits bound it; measured on
    synthetic scenes with oracle masks, joints 20 deg off: success 0.607 -> 0.627, AR_MSPD 0.868 ->
    0.886, with 5 / 10 / 15 / 20 deg all within one target of each other).

    ``other_starts``: more (pose, joint values) starts as plausible as the initial one (e.g. coarse
    hypotheses from exemplars at several configurations; None joint values: ``init_joints``'):
    every start is aligned for ``screen_rounds`` rounds, the best ``finalists`` by silhouette IoU
    are finished, and the joint restarts begin from the best of them; ``extra["start"]`` is its
    index (the initial pose being 0). Without a mask the object is segmented once, seeded at
    the initial pose.

    ``features``: shape-feature correspondences per link (:func:`link_anchors`: ``bhog``,
    ``shape-context``, ``chamfer``, ``ensemble``; ``none`` for the contour alone), found at each
    alignment's start and kept as point-to-point residuals whose weight (``anchor_weight`` x the
    mean squared reprojection error, against the contour's mean squared distance) fades by
    ``exp(-round / 2)``. (Synthetic scenes, oracle masks, joints 20 deg off: success 0.631 ->
    0.639, AR_MSPD 0.887 -> 0.939, 0.28 -> 0.53 s per object; weight 0.1 / 0.2 / 0.5 / 1 on a
    separate set: 0.659 / 0.698 / 0.690 / 0.635, none 0.675.) Only with a given ``mask`` unless
    ``unmasked_features``: against a segmentation's outline they cost more than they gave (same
    scenes, no mask: success 0.324 -> 0.332, median joint error 4.6 -> 3.9 deg, but AR_MSPD
    0.617 -> 0.594 and 0.73 -> 1.47 s per object).

    ``cover_mask``: with a mask, its outline stretches flagged occluded that the silhouette leaves
    uncovered push it outwards, as :func:`finepose.fine.refine`'s ``cover_mask``.

    ``centre_start_below`` (with a mask; 0: off): among the restarts, when the start's silhouette
    IoU with the mask is below this, also the start shifted parallel to the image so that its
    silhouette's centroid lands on the mask's (:func:`_centred_start`; the start's 0.1 translation
    error can leave a thin part, a ruler segment or a blade, clear of its outline). Synthetic scenes,
    oracle masks: test scenes 211 -> 215 of 244 (none lost), separate set 103 -> 104 of 125; 0.6:
    the same on the separate set; as one more screened start instead: 210. ``escape_deg`` (with a
    mask; 0: off): when the polished fit's IoU is below ``escape_below``, the start turned by
    +-that many degrees about each camera axis through the object's centre, each aligned; the best,
    polished, replaces the fit if its IoU is still higher (a start whose outline was met at a wrong
    tilt or a flipped lid). Test scenes 215 -> 217, separate set 104 -> 107 (15 deg: 217 / 105;
    35 deg: separate set 104; 15 and 25 deg together: 107; turning the fit instead of the start:
    no gain; below 0.95: no gain then, one target on the test scenes with the unfaded finish below,
    which is the default since stop 32). ``box_cuts_mask``: whether ``box`` may have cut the given
    ``mask`` (a crop), so that its outline along the box's sides is flagged occluded as without a
    mask; False (the default): a given mask is the whole visible mask, and a tight box drawn round
    it (``bbox_visib``) would otherwise flag every straight edge along the image axes, letting the
    silhouette grow past them (laptops fitted 6% too near, IoU 0.91). Test scenes 217 -> 226 of 244
    (none lost). (The rigid :func:`finepose.fine.refine` keeps flagging them: there the same
    change moved 26 of the YCB test set's 412 targets each way, within 5 deg & 5 px 378 -> 376,
    ADD-S 397 -> 396; LM-O 330 -> 332 and 346 -> 345 of 353.)

    ``whole_outline``: the mask's whole outline is aligned, not only its largest region's outer
    boundary: its other regions (pieces of the object that something in front cuts apart: a
    ruler's tip beyond an occluder) like that boundary, and its holes (a pair of scissors' finger
    loops, the gap between open blades) with the silhouette's holes, each rendered hole paired
    every round with the mask's hole it overlaps (:func:`_pair_holes`, IoU 0.5 or more; unpaired
    holes pull nothing). Synthetic scenes, oracle masks: test scenes 226 -> 229 of 244, separate
    set 109 -> 112 of 126, a fresh set (seed 99) 221 -> 221 of 249; the holes alone 229 / 110 /
    220. (Tried for the holes: pairs by centre distance and area, 229 / 110 / 221, but they paired
    a loop with a fragment of the other; all holes as one class, 227 / 110 / 224; the hole points
    matched with the outer outline's, 225 / 110 / 222; holes only in the free finish,
    225 / 110 / 222.)

    ``unfaded_finish_rounds`` (with a mask; 0: off): then that many rounds more from the result,
    without the prior and with ``outside_falloff`` 0, kept if its silhouette covers the mask
    better. The fading lets a fit keep part of its silhouette outside the mask (it might be under
    something in front), and a few fits stop there: a laptop's lid too wide beside a pair of
    scissors in front of it, IoU 0.92 and 22 deg off; weighed like the others those residuals
    pull it in (0.998, 0.5 deg). (Both sides alike throughout, ``outside_falloff=0``, lost more
    rulers than it gained laptops: test scenes 229 -> 226, separate set 112 -> 110.) Synthetic
    scenes, oracle masks, with ``escape_below`` 0.9 -> 0.95: test scenes 229 -> 230 of 244,
    separate set 112 -> 113 of 126, fresh sets (seed 99) 221 -> 224 of 249 and (seed 77)
    233 -> 235 of 250, none lost; 6 rounds: 231 / 112 / 226 / 235; the finish alone (escape
    below 0.9): 229 / 113 / 224.
    """
    from finepose.fine.ensemble import FEATURES

    t0 = time.perf_counter()
    if features not in FEATURES + ("none",):
        raise FineposeError(f"features must be one of {', '.join(FEATURES + ('none',))}, got {features!r}")
    camera.check_image(image, "image")
    renderer = renderer or default_renderer()
    q0 = model.clip_q(model.check_q(init_joints or {}, "initial joint values"))
    starts = [(init_pose, q0)] + [(p, model.clip_q(model.check_q(q if q is not None else q0, f"start {i + 1}'s joint values")))
                                  for i, (p, q) in enumerate(other_starts)]

    def failed(reason: str) -> Estimate:
        return Estimate(model.obj_id, None, failed=reason, time_s=time.perf_counter() - t0, extra={"joints": q0})

    if init_pose.t[2] <= 0:
        return failed(f"the initial pose is behind the camera (t_z = {init_pose.t[2]:.1f} mm)")
    bx = tuple(box) if box is not None else None
    try:
        if occluders is not None:
            camera.check_image(occluders, "occluders")
            occluders = np.asarray(occluders, bool)
        if mask is not None:
            camera.check_image(mask, "mask")
            obs = np.asarray(mask, bool)
        else:
            posed = model.posed(q0)
            obs = segment_object(image, camera, posed, init_pose, renderer, bx, **SEGMENTATION)
            renderer.forget(posed)
        # A given mask is the object's whole visible mask: a box drawn round it cannot have cut it,
        # so its straight stretches along the box's sides are outline, not occlusion (flagged, they
        # let the silhouette grow past them: laptops fitted 6% too near).
        ev = gather_evidence(obs, bx if mask is None or box_cuts_mask else None, n_points, occluders)
    except FineposeError as exc:
        return failed(str(exc))
    if mask is None and not unmasked_features:
        features = "none"
    args = dict(ev=ev, renderer=renderer, n_points=n_points, rounds=rounds, init_uncertainty=init_uncertainty, joints=joints,
                huber_px=huber_px, rigid_rounds=rigid_rounds, t0=t0, outside_falloff=outside_falloff, joint_step_deg=joint_step_deg,
                features=features, anchor_weight=anchor_weight, cover=cover_mask and mask is not None,
                outline=_observed_outline(ev, whole_outline))
    short = {**args, "rounds": screen_rounds}  # the same alignment, fewer rounds
    start = 0
    if len(starts) > 1:
        screened = [_align(image, camera, model, p, q, **short) for p, q in starts]
        order = sorted(range(len(starts)), key=lambda i: -(screened[i].score if screened[i].ok else -1.0))
        best = None
        for i in order[: max(1, finalists)]:
            if not screened[i].ok:
                continue
            # Finished from the start, not from the screened pose: the prior stays on the start.
            est = _align(image, camera, model, starts[i][0], starts[i][1], **args)
            if est.ok and (best is None or est.score > best.score):
                best, start = est, i
        if best is None:
            best = screened[order[0]]
    else:
        best = _align(image, camera, model, init_pose, q0, **args)
    pose0, q_start = starts[start]
    if joints and model.joints and best.ok and best.score < restart_below:
        for j in model.joints:
            step = np.radians(restart_deg) if j.type == "revolute" else 0.2 * (j.upper - j.lower)
            for sign in (1.0, -1.0):
                q = dict(q_start)
                q[j.name] = float(np.clip(q_start[j.name] + sign * step, j.lower, j.upper))
                if q[j.name] == q_start[j.name]:
                    continue
                est = _align(image, camera, model, pose0, q, **args)
                if est.ok and est.score > best.score:
                    best = est
        if mask is not None and centre_start_below > 0 and best.score < restart_below:
            centred = _centred_start(renderer, camera, model, pose0, q_start, obs, occluders, centre_start_below)
            if centred is not None:
                est = _align(image, camera, model, centred, q_start, **args)
                if est.ok and est.score > best.score:
                    best = est

    def polish(best: Estimate) -> Estimate:
        if mask is None:
            return best
        if tilt_polish_deg > 0 and best.ok:
            best = _tilt_polish(image, camera, model, best, tilt_polish_deg, tilt_polish_rounds, short)
        # The finishes from the result, without the prior (and the anchors): the free one kept if
        # it covers the mask at least as well, the unfaded one (both sides weighed alike) if better.
        for rounds_, keep_equal, more in ((free_finish_rounds, True, {}), (unfaded_finish_rounds, False, {"outside_falloff": 0.0})):
            if rounds_ > 0 and best.ok:
                fin = _align(image, camera, model, best.pose, best.extra["joints"],
                             **{**args, "init_uncertainty": None, "rounds": rounds_, "features": "none", **more})
                if fin.ok and (fin.score > best.score or (keep_equal and fin.score == best.score)):
                    best = fin
        return best

    best = polish(best)
    if mask is not None and escape_deg > 0 and best.ok and best.score < escape_below:
        # The start turned about each camera axis through the object's centre, each aligned; the
        # best of them, polished, replaces the fit if it still covers the mask better.
        centre = _posed_centre(model, pose0, q_start)
        cand = None
        for turned in turns_about_camera_axes(pose0, escape_deg, centre, in_plane=True):
            est = _align(image, camera, model, turned, q_start, **args)
            if est.ok and (cand is None or est.score > cand.score):
                cand = est
        if cand is not None and cand.score > best.score:
            cand = polish(cand)
            if cand.score > best.score:
                best = cand
    if mask is None and best.ok and segment_rounds > 1:
        # Cut the object out again with the refined silhouette as the seed, and align once more.
        try:
            posed = model.posed(best.extra["joints"])
            obs = segment_object(image, camera, posed, best.pose, renderer, bx, **SEGMENTATION)
            renderer.forget(posed)
            ev2 = gather_evidence(obs, bx, n_points, occluders)
            again = _align(image, camera, model, best.pose, best.extra["joints"], **{**args, "ev": ev2, "rigid_rounds": 0, "cover": False,
                                                                                  "outline": _observed_outline(ev2, whole_outline)})
            if again.ok:
                best = again
        except FineposeError:
            pass
    best.time_s = time.perf_counter() - t0
    if len(starts) > 1:
        best.extra["start"] = start
    return best
