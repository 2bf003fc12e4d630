"""LM-ICP: Levenberg-Marquardt over the 6-DoF pose that aligns the model's silhouette contour with
the observed image contour (thesis §3.2.2, SPEC §6 step 5).

The pose update ``(w, v)`` turns the model about its own origin (axis-angle ``w`` in the camera
frame) and shifts it by ``v`` mm: ``R' = exp(w) R``, ``t' = t + v``. Residuals are point-to-line
distances (px) from each projected model contour point to the tangent line of its corresponding
image contour point, plus optional point-to-point anchors (the shape-feature correspondences). The
model contour is re-rendered as the pose changes, because the silhouette generators slide over the
surface; between renders the 3D contour points are kept and only re-projected.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from finepose.fine.evidence import lambertian_fit
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose, rotation_exp, rotation_log
from finepose.models.object_model import ObjectModel
from finepose.render.contour import Contour, pixel_values, tangent_angles
from finepose.render.renderer import Renderer


@dataclass
class ImageEvidence:
    """The observed contour, densely sampled (every boundary pixel), for nearest-point queries.

    ``angle_weight_px`` converts a tangent-angle difference (radians) into pixels of distance, so a
    model point is matched to an image point that is near *and* runs the same way."""

    points: np.ndarray    # (M, 2) px
    tangents: np.ndarray  # (M,) rad
    normals: np.ndarray   # (M, 2) unit, pointing out of the object
    occluded: np.ndarray  # (M,) bool
    angle_weight_px: float = 8.0
    cover_occluded: bool = False  # the silhouette must cover the flagged stretches too (a trusted mask)
    tree: cKDTree = field(init=False, repr=False)
    free_idx: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.free_idx = np.nonzero(~self.occluded)[0]
        self.tree = cKDTree(self._features(self.points[self.free_idx], self.tangents[self.free_idx]))

    def _features(self, pts: np.ndarray, ang: np.ndarray) -> np.ndarray:
        a = self.angle_weight_px
        return np.column_stack([pts, a * np.cos(ang), a * np.sin(ang)])

    @classmethod
    def from_contour(cls, c: Contour, angle_weight_px: float = 8.0, cover_occluded: bool = False) -> "ImageEvidence":
        """``cover_occluded``: ``c`` is the outline of a mask that can be trusted whole (every
        pixel in it is the object's), so the model's silhouette must reach even its stretches
        flagged occluded (see :func:`lm_icp`)."""
        # For points ordered with positive signed area in (x, y) (y down), the outward normal is the
        # tangent turned by -90 deg in that frame: (t_y, -t_x).
        n = np.column_stack([np.sin(c.tangents), -np.cos(c.tangents)])
        return cls(c.points, c.tangents, n, c.occluded, angle_weight_px, cover_occluded)

    def match(self, pts: np.ndarray, ang: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
        """Index (into the dense contour) of each query point's oriented nearest neighbour, -1 where
        it is farther than ``max_dist`` in the joint (position, angle) metric."""
        if len(self.free_idx) == 0:
            return np.full(len(pts), -1), np.full(len(pts), np.inf)
        d, j = self.tree.query(self._features(pts, ang), k=1, distance_upper_bound=max_dist)
        idx = np.where(np.isfinite(d), self.free_idx[np.minimum(j, len(self.free_idx) - 1)], -1)
        return idx, d


def apply_update(pose: Pose, delta: np.ndarray) -> Pose:
    """``R' = exp(w) R``, ``t' = t + v`` for ``delta = (w (rad), v (mm))``."""
    return Pose(rotation_exp(delta[:3]) @ pose.R, pose.t + delta[3:])


def project_with_jacobian(camera: Camera, pose: Pose | tuple[np.ndarray, np.ndarray], pts_model: np.ndarray,
                          jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Projected points (N, 2), their Jacobian (N, 2, 6) w.r.t. the update ``(w, v)`` (None unless
    ``jacobian``), and depths. ``pose`` may be a bare ``(R, t)`` pair (hot loops skip the
    :class:`Pose` checks)."""
    R, t = (pose.R, pose.t) if isinstance(pose, Pose) else pose
    Xc = np.asarray(pts_model, dtype=np.float64) @ R.T + t
    X, Y, Z = Xc[:, 0], Xc[:, 1], np.maximum(Xc[:, 2], 1e-6)
    fx, fy, s = camera.fx, camera.fy, camera.K[0, 1]
    u = fx * X / Z + s * Y / Z + camera.cx
    v = fy * Y / Z + camera.cy
    if not jacobian:
        return np.column_stack([u, v]), None, Z
    # d(uv)/dXc = [[a0, a1, a2], [0, b1, b2]]; dXc/dw = -[r]x with r = Xc - t, dXc/dv = I;
    # their product written out (a third of the time of building both and multiplying).
    a0, a1, a2 = fx / Z, s / Z, -(fx * X + s * Y) / Z**2
    b1, b2 = fy / Z, -fy * Y / Z**2
    r0, r1, r2 = X - t[0], Y - t[1], Xc[:, 2] - t[2]
    J = np.empty((len(Xc), 2, 6))
    J[:, 0, 0] = a2 * r1 - a1 * r2
    J[:, 0, 1] = a0 * r2 - a2 * r0
    J[:, 0, 2] = a1 * r0 - a0 * r1
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 5] = a0, a1, a2
    J[:, 1, 0] = b2 * r1 - b1 * r2
    J[:, 1, 1] = -b2 * r0
    J[:, 1, 2] = b1 * r0
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = 0.0, b1, b2
    return np.column_stack([u, v]), J, Z


@dataclass
class IcpResult:
    pose: Pose
    iterations: int
    error_trace: list[float]     # robust mean point-to-line distance (px) per iteration
    inlier_fraction: float
    model_contour: Contour | None = None


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array, the same number at a third of its overhead (LM-ICP takes one
    or two every iteration)."""
    n = len(x)
    if n == 0:
        return float("nan")
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    p = np.partition(x, (h - 1, h))
    return float((p[h - 1] + p[h]) / 2.0)


def _huber_weights(r: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


class _Silhouette:
    """The model's rendered silhouette at the current pose: its contour (with 3D points), the depth
    of every image pixel inside it (to tell occlusion boundaries from object boundaries) and, when
    asked, its interior edges (colour and crease edges of the shaded render) as 3D points."""

    def __init__(self, renderer: Renderer, camera: Camera, model: ObjectModel, pose: Pose, n_points: int,
                 interior: int = 0, photo_points: int = 0):
        import cv2

        from finepose.geometry.projection import backproject
        from finepose.render.contour import contour_from_render

        # Interior edges from the albedo alone (no shading): colour boundaries do not move with the
        # light, shading edges do. Models without colour have none.
        interior = interior if model.has_color else 0
        photo_points = photo_points if model.has_color else 0
        res, (x0, y0) = renderer.render_window(camera, model, pose, margin_px=3, rgb=(interior + photo_points) > 0, ambient=1.0,
                                               normals=photo_points > 0)
        self.contour = contour_from_render(res, (x0, y0), camera, pose, n_points, model.name)
        inside = (res.mask > 0).astype(np.uint8)
        self.inside_dist = cv2.distanceTransform(inside, cv2.DIST_L2, 3)
        self.offset = np.array([x0, y0])
        self.window = (x0, y0, x0 + res.mask.shape[1], y0 + res.mask.shape[0])
        self.interior_3d = np.zeros((0, 3))
        self.interior_normal = np.zeros((0, 2))
        self.photo_3d = np.zeros((0, 3))
        self.photo_albedo = np.zeros((0, 3))
        self.photo_normal = np.zeros((0, 3))
        if photo_points > 0:
            ys, xs = np.nonzero(self.inside_dist >= 2.0)
            if len(xs) > photo_points:
                keep = np.linspace(0, len(xs) - 1, photo_points).astype(int)
                ys, xs = ys[keep], xs[keep]
            if len(xs) >= 12:
                uvp = np.column_stack([xs + x0 + 0.5, ys + y0 + 0.5])
                pcp = backproject(uvp, res.depth[ys, xs], camera.K)
                self.photo_3d = (pcp - pose.t) @ pose.R
                self.photo_albedo = res.rgb[ys, xs].astype(np.float64)
                self.photo_normal = res.normals[ys, xs].astype(np.float64)
        if interior > 0:
            gray = cv2.GaussianBlur(cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY), (0, 0), 1.0)
            e = cv2.Canny(gray, 40, 100, L2gradient=True) > 0
            e &= self.inside_dist >= 3.0  # the outline belongs to the contour term
            ys, xs = np.nonzero(e)
            if len(xs) > interior:
                keep = np.linspace(0, len(xs) - 1, interior).astype(int)
                ys, xs = ys[keep], xs[keep]
            if len(xs):
                gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
                gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
                a = np.arctan2(gy[ys, xs], gx[ys, xs])
                uv = np.column_stack([xs + x0 + 0.5, ys + y0 + 0.5])
                pc = backproject(uv, res.depth[ys, xs], camera.K)
                self.interior_3d = (pc - pose.t) @ pose.R
                self.interior_normal = np.column_stack([np.cos(a), np.sin(a)])

    def depth_inside(self, pts: np.ndarray) -> np.ndarray:
        """How far (px) each image point lies inside the silhouette (0 on or outside it)."""
        return pixel_values(self.inside_dist, pts - self.offset)


def lm_icp(
    renderer: Renderer,
    camera: Camera,
    model: ObjectModel,
    init_pose: Pose,
    evidence: ImageEvidence,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    anchor_weight: float = 0.2,
    n_points: int = 160,
    max_iterations: int = 30,
    rerender_every: int = 3,
    max_match_px: float = 40.0,
    tol_px: float = 0.02,
    occlusion_aware: bool = True,
    outside_falloff: float = 2.0,
    prior_sigma: tuple[float, float, float] | None = None,
    prior_weight: float = 10.0,
    edges=None,
    interior_points: int = 150,
    interior_weight: float = 0.5,
    photo=None,
    photo_points: int = 250,
    photo_weight: float = 1.0,
    box: tuple[float, float, float, float] | None = None,
    box_weight: float = 200.0,
    hidden: np.ndarray | None = None,
) -> IcpResult:
    """Refine ``init_pose`` by LM-ICP against the observed contour in ``evidence``.

    Both directions count: every model contour point is pulled to its oriented nearest image contour
    point, and every image contour point to its nearest model contour point. With
    ``occlusion_aware``, image contour points lying well inside the current silhouette are taken for
    occlusion boundaries (something in front cuts the object there) and pull nothing; the margin
    shrinks as the fit converges. Image contour points flagged occluded pull nothing, unless
    ``evidence.cover_occluded``: then they push the outline outwards where the silhouette leaves
    them uncovered (never inwards) — as targets of the model points near them and by themselves.

    Args:
        anchors: optional ``(points_3d (K, 3) model frame, image_points (K, 2))`` correspondences
            (from the shape features) kept as point-to-point residuals; their weight fades as the
            contour term takes over.
        n_points: model contour points per render.
        rerender_every: iterations between silhouette re-renders (the 3D points slide slowly).
        max_match_px: correspondences farther than this (joint position/angle metric) are dropped;
            the gate tightens to a few robust standard deviations as the fit converges.
        tol_px: stop when an iteration improves the mean error by less than this.
        outside_falloff: with ``occlusion_aware``, residuals that put the model's outline outside
            the observed one (which an occluder explains) lose weight as ``(k / r) ** falloff``
            beyond the inlier band ``k``, on top of the Huber weight; 0 treats both sides alike.
            Measured on synthetic scenes with oracle masks (contour ICP): within 5 deg & 5 px
            0.758 -> 0.818 (LM-O models), 0.701 -> 0.786 (YCB).
        prior_sigma: ``(rotation rad, sideways mm, depth mm)`` uncertainty of ``init_pose``: a
            Gaussian prior that keeps the fit from wandering off where the evidence is weak
            (partial contours, poor segmentation). None: no prior.
        prior_weight: strength of the prior relative to the contour evidence.
        edges: an :class:`~finepose.fine.evidence.EdgeMap` of the image: the model's interior edges
            (colour boundaries and creases of its shaded render, inside the outline) are then pulled
            onto image edges of the same orientation, which pins down rotations that the outline
            alone leaves open (partial contours, near-symmetric outlines).
        interior_points: interior edge points per render; interior_weight: their total weight
            relative to the contour term.
        photo: a :class:`~finepose.fine.evidence.PhotoImage`: points inside the silhouette should
            show the model's colour (its albedo render) lit by a Lambertian light, ``albedo *
            (ambient + n . L)`` with ambient and L fitted every round by least squares, which
            settles rotations that leave the outline unchanged.
        photo_points, photo_weight: points per render and total weight relative to the contour.
        box: the object's visible box ``(x, y, w, h)`` (BOP convention): the projected
            silhouette's extremes are pulled to its four sides, robustly (a side passed by far,
            where something hides the object, pulls little).
        box_weight: weight of each side, in contour points.
        hidden: (H, W) bool, pixels where something else is seen (other objects, see
            :func:`~finepose.render.contour.hidden_region`): model contour points projecting there may
            lie under it and pull nothing.
    """
    pose = init_pose
    prior_R, prior_t = init_pose.R, init_pose.t
    lam = 1e-3
    trace: list[float] = []
    sil: _Silhouette | None = None
    gate = max_match_px
    inlier = 0.0
    it = 0
    img_pts, img_n = evidence.points, evidence.normals
    free_all = ~evidence.occluded
    aw_img = evidence.angle_weight_px
    whole = ImageEvidence(img_pts, evidence.tangents, img_n, np.zeros(len(img_pts), bool), aw_img) if evidence.cover_occluded else None
    img_feat = evidence._features(img_pts, evidence.tangents)  # the image points' match features, fixed
    for it in range(1, max_iterations + 1):
        if sil is None or (it - 1) % rerender_every == 0:
            try:
                sil = _Silhouette(renderer, camera, model, pose, n_points, interior_points if edges is not None else 0,
                                  photo_points if photo is not None else 0)
            except Exception:  # the model left the view: keep the last pose
                break
        P3 = sil.contour.points_3d
        # The contour points projected once per pose (with the Jacobian), for both directions'
        # residuals; a trial step's one projection serves its in-front check and its cost alike.
        uv, J3, _ = project_with_jacobian(camera, pose, P3)
        ang = tangent_angles(uv, 2)
        # Image points that count this round: not flagged, and not deep inside the silhouette.
        depth_in = sil.depth_inside(img_pts)
        free = free_all.copy()
        if occlusion_aware:
            free &= depth_in <= max(3.0, 0.5 * gate)
        if free.sum() < 8:
            break
        # Model -> image: each model point to its oriented nearest free image point; with
        # ``cover_occluded`` to the nearest of all, a flagged one pulling only outwards.
        ev = whole if whole is not None else ImageEvidence(img_pts, evidence.tangents, img_n, ~free, aw_img)
        idx, _ = ev.match(uv, ang, gate)
        ok = idx >= 0
        if hidden is not None:
            ok &= ~pixel_values(hidden, uv)
        if ok.sum() < 8:
            break
        q, n = img_pts[idx[ok]], img_n[idx[ok]]
        m_one_sided = ~free[idx[ok]]
        # Image -> model: each free image point to its nearest model point (line of the model
        # contour). With ``cover_occluded`` also the flagged ones the silhouette leaves uncovered:
        # the object may go on under the occluder there, but it cannot end short of what is seen,
        # so they may push the outline outwards only.
        mtree = cKDTree(np.column_stack([uv, aw_img * np.cos(ang), aw_img * np.sin(ang)]))
        pull = free | (~free_all & (depth_in < 0.5)) if evidence.cover_occluded else free
        fi = np.nonzero(pull)[0]
        dq, jq = mtree.query(img_feat[fi], distance_upper_bound=gate)
        okq = np.isfinite(dq)
        jq = jq[okq]
        qi = img_pts[fi[okq]]
        one_sided = ~free[fi[okq]]
        nm = np.column_stack([np.sin(ang[jq]), -np.cos(ang[jq])])

        # Each term: residuals and Jacobian at a pose, with correspondences fixed for this round;
        # kept as (term, weights, its residuals and Jacobian at ``pose``), those taken once. A
        # term is called with the pose and, as ``p3``, the contour points' projection there (and
        # its Jacobian when ``want_J``).
        terms: list = []

        def contour_m(p, want_J=True, p3=None, okm=ok, q=q, n=n):
            puv, pJ = p3
            return np.einsum("ij,ij->i", puv[okm] - q, n), (np.einsum("ij,ijk->ik", n, pJ[okm]) if want_J else None)

        def contour_i(p, want_J=True, p3=None, jq=jq, qi=qi, nm=nm):
            puv, pJ = p3
            return np.einsum("ij,ij->i", puv[jq] - qi, nm), (np.einsum("ij,ijk->ik", nm, pJ[jq]) if want_J else None)

        at_m, at_i = contour_m(pose, True, (uv, J3)), contour_i(pose, True, (uv, J3))
        r_m, r_i = at_m[0], at_i[0]
        scale = 1.4826 * _median(np.abs(np.concatenate([r_m, r_i]))) + 0.3
        k_h = 1.5 * scale
        w_m = _huber_weights(r_m, k_h)
        # Equal say for both directions whatever their point counts.
        w_i = _huber_weights(r_i, k_h) * (len(r_m) / max(len(r_i), 1))
        if occlusion_aware and outside_falloff > 0:
            # Positive residuals put the model's outline outside the observed one, which an occluder
            # explains; negative ones put visible object pixels outside the model, which nothing
            # does. The first kind fades fast beyond the inlier band.
            fm, fi_ = r_m > k_h, r_i > k_h
            w_m[fm] *= (k_h / r_m[fm]) ** outside_falloff
            w_i[fi_] *= (k_h / r_i[fi_]) ** outside_falloff
        w_i[one_sided & (r_i > 0)] = 0.0
        w_m[m_one_sided & (r_m > 0)] = 0.0
        terms.append((contour_m, w_m, at_m))
        if len(r_i):
            terms.append((contour_i, w_i, at_i))
        if edges is not None and len(sil.interior_3d) >= 8:
            x0w, y0w, x1w, y1w = sil.window
            pad = int(gate) + 2
            tree, epts, enrm = edges.points_in(x0w - pad, y0w - pad, x1w + pad, y1w + pad)
            if tree is not None:
                iuv, _, _ = project_with_jacobian(camera, pose, sil.interior_3d, False)
                na = np.arctan2(sil.interior_normal[:, 1], sil.interior_normal[:, 0])
                dq2, jq2 = tree.query(np.column_stack([iuv, 6.0 * np.cos(2 * na), 6.0 * np.sin(2 * na)]),
                                      distance_upper_bound=min(gate, 12.0))
                okk = np.isfinite(dq2)
                if okk.sum() >= 8:
                    E3, Eq, En = sil.interior_3d[okk], epts[jq2[okk]], enrm[jq2[okk]]

                    def interior_term(p, want_J=True, p3=None, E3=E3, Eq=Eq, En=En):
                        puv, pJ, _ = project_with_jacobian(camera, p, E3, want_J)
                        return np.einsum("ij,ij->i", puv - Eq, En), (np.einsum("ij,ijk->ik", En, pJ) if want_J else None)

                    at_e = interior_term(pose)
                    terms.append((interior_term, interior_weight * len(r_m) / okk.sum() * _huber_weights(at_e[0], k_h), at_e))
        if photo is not None and len(sil.photo_3d) >= 12:
            Ph3 = sil.photo_3d
            puv0, pJ0, _ = project_with_jacobian(camera, pose, Ph3)
            col, gx0, gy0 = photo.sample(puv0)
            alb = sil.photo_albedo
            # Lambertian illumination fitted at the current pose, then held.
            pred = lambertian_fit(col, sil.photo_normal, alb)

            def photo_residuals(c_, gx_, gy_, pJ, pred=pred):
                rr = (c_ - pred).reshape(-1)
                if pJ is None:
                    return rr, None
                G = np.stack([gx_, gy_], axis=2)  # (N, 3, 2)
                return rr, np.einsum("ncj,njk->nck", G, pJ).reshape(-1, 6)

            def photo_term(p, want_J=True, p3=None, Ph3=Ph3):
                puv, pJ, _ = project_with_jacobian(camera, p, Ph3, want_J)
                return photo_residuals(*photo.sample(puv), pJ)

            at_p = photo_residuals(col, gx0, gy0, pJ0)  # the sample at hand: photo_term(pose)
            r_p = at_p[0]
            s_p = 1.4826 * _median(np.abs(r_p)) + 1.0
            w_p = _huber_weights(r_p, 1.5 * s_p) * photo_weight * (len(r_m) / len(r_p)) * (scale / s_p) ** 2
            terms.append((photo_term, w_p, at_p))
        if box is not None:
            bx, by, bw, bh = box
            # Extreme pixel centres of the visible part: x + 0.5 and x + w + 0.5 (no +1 in BOP boxes).
            sides = (bx + 0.5, by + 0.5, bx + bw + 0.5, by + bh + 0.5)
            ext = np.array([np.argmin(uv[:, 0]), np.argmin(uv[:, 1]), np.argmax(uv[:, 0]), np.argmax(uv[:, 1])])
            sign = np.array([1.0, 1.0, -1.0, -1.0])  # > 0: the silhouette stops short of that side
            comp = np.array([0, 1, 0, 1])
            Pb = P3[ext]

            def box_term(p, want_J=True, p3=None, Pb=Pb):
                puv, pJ, _ = project_with_jacobian(camera, p, Pb, want_J)
                rr = sign * (puv[np.arange(4), comp] - np.array(sides))
                return rr, ((sign[:, None] * pJ[np.arange(4), comp]) if want_J else None)

            at_b = box_term(pose)
            # Robust: a side that the silhouette passes by far (something hides the object there)
            # pulls little.
            w_b = box_weight * _huber_weights(at_b[0], 3.0 * scale + 2.0)
            terms.append((box_term, w_b, at_b))
        if anchors is not None and anchor_weight > 0 and len(anchors[0]):
            A3, A2 = anchors

            def anchor_term(p, want_J=True, p3=None):
                puv, pJ, _ = project_with_jacobian(camera, p, A3, want_J)
                return (puv - A2).reshape(-1), (pJ.reshape(-1, 6) if want_J else None)

            at_a = anchor_term(pose)
            terms.append((anchor_term, anchor_weight * np.exp(-it / 5.0) * _huber_weights(at_a[0], 3.0), at_a))
        if prior_sigma is not None:
            # The contour points are strongly correlated: count them as ~n/10 independent ones.
            pw = prior_weight * max(len(r_m), 1) / 10.0 * scale**2
            sig = np.array([prior_sigma[0]] * 3 + [prior_sigma[1], prior_sigma[1], prior_sigma[2]], float)

            def prior_term(p, want_J=True, p3=None):
                rv = rotation_log(p.R @ prior_R.T)
                return np.concatenate([rv, p.t - prior_t]) / sig, (np.diag(1.0 / sig) if want_J else None)

            terms.append((prior_term, np.full(6, pw), prior_term(pose)))

        def cost(p, p3) -> float:
            return float(sum(np.sum(wt * fn(p, False, p3)[0] ** 2) for fn, wt, _ in terms))

        H = np.zeros((6, 6))
        g = np.zeros(6)
        old_cost = 0.0  # cost(pose), from the residuals at hand
        for _, wt, (rr, JJ) in terms:
            H += JJ.T @ (wt[:, None] * JJ)
            g += JJ.T @ (wt * rr)
            old_cost += float(np.sum(wt * rr**2))
        err = float(np.sum(w_m * np.abs(r_m)) / max(np.sum(w_m), 1e-9))
        trace.append(err)
        inlier = float(ok.mean())
        improved = False
        for _ in range(8):
            A = H + lam * np.diag(np.diag(H) + 1e-9)
            try:
                delta = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            cand = apply_update(pose, delta)
            uv_c, _, z_c = project_with_jacobian(camera, cand, P3, False)
            if (z_c <= 1e-3).any() or cand.t[2] <= 0:
                lam *= 10
                continue
            if cost(cand, (uv_c, None)) < old_cost:
                pose = cand
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 4
        gate = max(4.0 * scale + 2.0, min(gate, 4.0 * scale + 10.0))
        if not improved or (len(trace) > 3 and trace[-2] - trace[-1] < tol_px and trace[-1] < 1.0):
            if (it - 1) % rerender_every != 0:
                sil = None  # one more round with fresh generators and matches before giving up
                continue
            break
    return IcpResult(pose=pose, iterations=it, error_trace=trace, inlier_fraction=inlier,
                     model_contour=sil.contour if sil is not None else None)
