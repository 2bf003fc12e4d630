"""Object evidence for fine alignment: the object's visible mask inside its box and its contour.

Without a given mask the object is segmented from the image, seeded by the silhouette rendered at the
initial pose: by default a dense CRF over colour likelihoods and the silhouette as a soft spatial
prior; or GrabCut (eroded silhouette: probably object; dilated ring: probably background; outside
the box: surely background; the model's rendered colours as certain foreground).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from finepose.errors import FineposeError
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.models.object_model import ObjectModel
from finepose.render.contour import (Contour, border_flags, closed_length, hidden_region, mask_boundaries, mask_contour,
                                     pixel_values, resample_closed, tangent_angles)
from finepose.render.renderer import Renderer

MIN_MASK_PX = 30
# A mask's outline counts as cut by the box or the image border within this (px) of it: only
# where it runs along the border, not where it just touches it.
CUT_BORDER_PX = 0.6
# Regions and holes of a mask smaller than this (px) are left out of its outline: a pixel-wide gap
# comes and goes with a fraction of a pixel's motion.
MIN_LOOP_AREA_PX = 16.0
# Silhouette pixels farther than this (px) from the object's mask are where something nobody
# segmented may hide the object (see :func:`finepose.fine.refine.window_iou`'s ``far_weight``).
FAR_OUTSIDE_PX = 3.0


@dataclass
class Evidence:
    mask: np.ndarray          # (H, W) bool visible mask
    dense: Contour            # every boundary pixel, for nearest-point queries
    sampled: Contour          # evenly resampled, for the shape features
    box: tuple[float, float, float, float] | None
    hidden: np.ndarray | None = None  # (H, W) bool: where the object may lie under other things seen (render.contour.hidden_region)
    given: bool = False  # the mask came with the image (an instance segmentation), not from segmenting it here

    @cached_property
    def far_outside(self) -> np.ndarray:
        """(H, W) bool: the pixels farther than :data:`FAR_OUTSIDE_PX` from the mask."""
        import cv2

        return cv2.distanceTransform((~self.mask).astype(np.uint8), cv2.DIST_L2, 3) > FAR_OUTSIDE_PX


def _largest_component(mask: np.ndarray, prefer: np.ndarray | None = None) -> np.ndarray:
    import cv2

    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA].astype(float)
    if prefer is not None:
        overlap = np.array([np.sum(prefer[lab == i]) for i in range(1, n)], float)
        areas = areas + 4 * overlap
    keep = 1 + int(np.argmax(areas))
    # Keep other large pieces too (an occluder may split the object in two).
    big = [1 + i for i, a in enumerate(stats[1:, cv2.CC_STAT_AREA]) if a >= 0.25 * stats[keep, cv2.CC_STAT_AREA]]
    return np.isin(lab, big)


def box_aligned_pose(camera: Camera, model: ObjectModel, pose: Pose, box: tuple[float, float, float, float]) -> Pose:
    """``pose`` shifted sideways so that the model's projected box fits the object's visible ``box``
    (x, y, w, h px): centred on it along an axis where the two are about as wide, else moved just
    enough to hold it (the visible part of an occluded object lies inside its projection).

    The refine tier's initial pose may be off sideways by a tenth of the object's size; seeding the
    segmentation with the silhouette where the box says the object is gives GrabCut better seeds
    (measured on LM-O: mean IoU with the visible masks 0.595 -> 0.630)."""
    from finepose.geometry.projection import projected_box

    pb = projected_box(pose, camera.K, model.vertices)
    if pb is None:
        return pose

    def shift(a: float, b: float, c: float, d: float) -> float:
        if b - a >= 0.85 * (d - c):
            return 0.5 * (a + b) - 0.5 * (c + d)
        return a - c if a < c else b - d if b > d else 0.0

    bx, by, bw, bh = box
    dx = shift(bx, bx + bw, pb[0], pb[0] + pb[2])
    dy = shift(by, by + bh, pb[1], pb[1] + pb[3])
    z = float(pose.t[2])
    return Pose(pose.R, pose.t + np.array([dx * z / camera.fx, dy * z / camera.fy, 0.0]))


def _clip_window(window: tuple[int, int, int, int] | None, W: int, H: int) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` cut to a W x H image (the whole image for None), at least 1 px wide."""
    x0, y0, x1, y1 = (0, 0, W, H) if window is None else (max(window[0], 0), max(window[1], 0), min(window[2], W), min(window[3], H))
    return x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)


@dataclass
class _Seed:
    """The object's neighbourhood for segmentation: the silhouette at the seed pose and the box in
    the image, and the region of interest cut out and scaled by ``scale`` (``small``: RGB;
    ``sil_s``, ``box_s``: the silhouette and box there); ``obj_px`` is the silhouette's size (square
    root of its area) in the scaled pixels."""

    sil: np.ndarray
    roi: tuple[int, int, int, int]
    scale: float
    small: np.ndarray
    sil_s: np.ndarray
    box_s: np.ndarray
    has_box: bool
    obj_px: float
    colours: np.ndarray | None  # (N, 3) uint8 RGB of the model's render, where it has colours


def _seed(image, camera, model, pose, renderer, box, max_side_px: int, colours: bool) -> _Seed:
    import cv2

    H, W = image.shape[:2]
    res, (x0, y0) = renderer.render_window(camera, model, pose, margin_px=2, rgb=colours and model.has_color)
    sil = np.zeros((H, W), bool)
    ix0, iy0 = max(x0, 0), max(y0, 0)
    ix1, iy1 = min(x0 + res.mask.shape[1], W), min(y0 + res.mask.shape[0], H)
    if ix1 <= ix0 or iy1 <= iy0:
        raise FineposeError("the initial pose puts the model outside the image")
    sil[iy0:iy1, ix0:ix1] = res.mask[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] > 0
    in_box = np.zeros((H, W), bool)
    if box is not None:
        bx0_, by0_ = int(np.floor(box[0])), int(np.floor(box[1]))
        in_box[max(by0_, 0):int(np.ceil(box[1] + box[3])) + 1, max(bx0_, 0):int(np.ceil(box[0] + box[2])) + 1] = True
    if sil.sum() < MIN_MASK_PX and not in_box.any():
        raise FineposeError("the model projects to fewer than 30 pixels at the initial pose")
    ys, xs = np.nonzero(sil | in_box)
    size = max(np.ptp(xs), np.ptp(ys)) + 1
    # Region of interest: the silhouette and the box, with a margin.
    m = int(0.2 * size) + 4
    rx0, ry0 = int(max(xs.min() - m, 0)), int(max(ys.min() - m, 0))
    rx1, ry1 = int(min(xs.max() + 1 + m, W)), int(min(ys.max() + 1 + m, H))
    roi = image[ry0:ry1, rx0:rx1]
    s = min(1.0, max_side_px / max(roi.shape[:2]))
    dsize = (max(1, round(roi.shape[1] * s)), max(1, round(roi.shape[0] * s)))
    small = cv2.resize(roi, dsize, interpolation=cv2.INTER_AREA)
    sil_s = cv2.resize(sil[ry0:ry1, rx0:rx1].astype(np.uint8), dsize, interpolation=cv2.INTER_NEAREST)
    box_s = cv2.resize(in_box[ry0:ry1, rx0:rx1].astype(np.uint8), dsize, interpolation=cv2.INTER_NEAREST) > 0
    colours = res.rgb[res.mask > 0] if res.rgb is not None else None
    return _Seed(sil, (rx0, ry0, rx1, ry1), s, np.ascontiguousarray(small), sil_s, box_s, box is not None,
                 max(np.sqrt(max(sil.sum(), 1)), 4.0) * s, colours)


def _grabcut_foreground(seed: _Seed, margins: tuple[float, float], iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """GrabCut's foreground (h, w) uint8 in the scaled region of interest, and its seeds."""
    import cv2

    sil_s, box_s, small = seed.sil_s, seed.box_s, seed.small
    k_in = max(1, int(margins[0] * seed.obj_px))
    k_out = max(2, int(margins[1] * seed.obj_px))
    inner = cv2.erode(sil_s, np.ones((2 * k_in + 1, 2 * k_in + 1), np.uint8)) > 0
    core = cv2.erode(sil_s, np.ones((4 * k_in + 1, 4 * k_in + 1), np.uint8)) > 0
    outer = cv2.dilate(sil_s, np.ones((2 * k_out + 1, 2 * k_out + 1), np.uint8)) > 0
    lab = np.full(sil_s.shape, cv2.GC_BGD, np.uint8)
    if seed.has_box:
        # The object's visible part lies inside its box: outside is background, inside is open,
        # leaning to the object where the (dilated) initial silhouette covers it.
        lab[box_s] = cv2.GC_PR_BGD
        lab[box_s & outer] = cv2.GC_PR_FGD
        lab[box_s & core] = cv2.GC_FGD
    else:
        lab[outer] = cv2.GC_PR_BGD
        lab[sil_s > 0] = cv2.GC_PR_FGD
        lab[inner] = cv2.GC_PR_FGD
        lab[core] = cv2.GC_FGD
    seeds_fg = np.isin(lab, (cv2.GC_FGD, cv2.GC_PR_FGD))
    if not seeds_fg.any():
        raise FineposeError("the initial silhouette does not reach the object's box")
    img = small
    cols = seed.colours
    if cols is not None and len(cols) >= 16:
        # The model's own colours as certain foreground: a strip below the image.
        n = small.shape[1] * 4
        pick = cols[np.linspace(0, len(cols) - 1, n).astype(int)].reshape(4, small.shape[1], 3)
        img = np.vstack([small, pick.astype(np.uint8)])
        lab = np.vstack([lab, np.full((4, small.shape[1]), cv2.GC_FGD, np.uint8)])
    if not np.any(lab == cv2.GC_BGD) and not np.any(lab == cv2.GC_PR_BGD):
        lab[0, :] = cv2.GC_BGD
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    # GrabCut seeds its k-means from OpenCV's process-wide RNG: reset it, so that a result does not
    # depend on what the process segmented before (identical results for any number of workers).
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(np.ascontiguousarray(img), lab, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        pass  # degenerate colour statistics: keep the seeds
    return np.isin(lab[: small.shape[0]], (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8), seeds_fg


def _prior_crf_foreground(seed: _Seed, prior_width: float, rounds: int = 2, colour_components: int = 5,
                          max_samples: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """Foreground (h, w) uint8 in the scaled region of interest by a dense CRF whose unaries are the
    seed silhouette as a soft spatial prior times colour likelihoods, and the seeds it trusts.

    The prior is a logistic function of the signed distance to the silhouette's outline with width
    ``prior_width`` x the object's size (zero outside the box); the colour models are Lab GMMs of
    the pixels more than two widths inside the outline (object) and more than two widths outside
    it or outside the box (background), fitted again from the cut for each of ``rounds``. Unlike
    GrabCut's hard seed classes, the prior is weighed against the colours everywhere, and the
    bilateral kernel of the dense CRF snaps the outline to colour edges."""
    import cv2

    from finepose.cnn.crf import CrfParams, dense_crf
    from finepose.coarse.library import fit_gmm, gmm_log_likelihood, lab_colors

    sil_s, box_s = seed.sil_s, seed.box_s
    sd = cv2.distanceTransform(sil_s, cv2.DIST_L2, 3) - cv2.distanceTransform(1 - sil_s, cv2.DIST_L2, 3)
    tau = max(prior_width * seed.obj_px, 1.0)
    prior = np.clip(1.0 / (1.0 + np.exp(-sd / tau)), 0.02, 0.98)
    inside = box_s if seed.has_box else np.ones_like(box_s)
    prior[~inside] = 1e-3
    fg_sel = (sd > 2 * tau) & inside
    bg_sel = (sd < -2 * tau) | ~inside
    if fg_sel.sum() < 30:  # a thin silhouette: its own pixels
        fg_sel = (sil_s > 0) & inside
    prior_logit = np.log(prior / (1.0 - prior))
    lab = lab_colors(seed.small)
    rng = np.random.default_rng(0)

    def samples(sel: np.ndarray) -> np.ndarray:
        X = lab[sel.reshape(-1)]
        return X[np.sort(rng.choice(len(X), max_samples, replace=False))] if len(X) > max_samples else X

    for r in range(rounds):
        post = prior
        fg_x, bg_x = samples(fg_sel), samples(bg_sel)
        if len(fg_x) >= 30 and len(bg_x) >= 30:
            fg_g = fit_gmm(fg_x, colour_components, 0, reg_covar=4.0, max_iter=20, tol=1e-2)
            bg_g = fit_gmm(bg_x, colour_components, 0, reg_covar=4.0, max_iter=20, tol=1e-2)
            llr = np.clip(gmm_log_likelihood(fg_g, lab) - gmm_log_likelihood(bg_g, lab), -8.0, 8.0).reshape(sil_s.shape)
            post = 1.0 / (1.0 + np.exp(-(llr + prior_logit)))
        q = dense_crf(seed.small, np.stack([1.0 - post, post]).astype(np.float32),
                      CrfParams(smooth_weight=3.0, smooth_sxy=3.0, appearance_weight=5.0, appearance_sxy=20.0,
                                appearance_srgb=10.0, iterations=5))
        cut = (q[1] > q[0]).astype(np.uint8)
        if r + 1 < rounds:
            # Colour models again from this cut (2 px in from its outline on either side): the
            # seed's core may hold background where the seed pose is off.
            e = np.ones((5, 5), np.uint8)
            nf = (cv2.erode(cut, e) > 0) & inside
            nb = (cv2.erode(1 - cut, e) > 0) | ~inside
            if nf.sum() >= 30 and nb.sum() >= 30:
                fg_sel, bg_sel = nf, nb
    return cut, fg_sel


SEGMENT_METHODS = ("crf", "grabcut")


def segment_object(
    image: np.ndarray, camera: Camera, model: ObjectModel, pose: Pose, renderer: Renderer,
    box: tuple[float, float, float, float] | None = None, method: str = "crf", iterations: int = 2,
    max_side_px: int = 220, margins: tuple[float, float] = (0.08, 0.09), prior_width: float = 0.08,
) -> np.ndarray:
    """The object's visible mask (H, W), seeded with the silhouette rendered at ``pose``.

    ``method``:

    - ``crf`` (default): a dense CRF over colour likelihoods and the silhouette as a soft spatial
      prior of width ``prior_width`` x the object's size (see :func:`_prior_crf_foreground`).
      Measured on real LM-O from the refine tier's 15 deg starts: mean IoU with the visible masks
      0.730 -> 0.751 against GrabCut, refined AR_MSPD 0.849 -> 0.864 (prior widths 0.06-0.10 gave
      0.853-0.861 with one colour round, 0.03 and 0.15 about 0.84). On synthetic scenes of
      colourless meshes (YCB) GrabCut does better (ADD-S 0.889 against 0.855).
    - ``grabcut``: GrabCut seeded with the silhouette: ``margins = (inner, outer)`` as fractions of
      its size, eroded by ``inner`` probably object (by twice that, surely), dilated by ``outer`` the
      rest of what may be; ``iterations`` GrabCut rounds. Wider margins suit poses that are
      further off; where the model has colours they are appended as certain foreground.

    The region of interest is scaled to at most ``max_side_px``."""
    import cv2

    if method not in SEGMENT_METHODS:
        raise FineposeError(f"segmentation method must be one of {', '.join(SEGMENT_METHODS)}, got {method!r}")
    H, W = image.shape[:2]
    seed = _seed(image, camera, model, pose, renderer, box, max_side_px, colours=method == "grabcut")
    if method == "grabcut":
        fg, seeds_fg = _grabcut_foreground(seed, margins, iterations)
    else:
        fg, seeds_fg = _prior_crf_foreground(seed, prior_width)
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    if fg.sum() / seed.scale**2 < MIN_MASK_PX:
        # Nothing found that the colours believe in: fall back on the seeds.
        fg = seeds_fg.astype(np.uint8)
    rx0, ry0, rx1, ry1 = seed.roi
    full = np.zeros((H, W), bool)
    full[ry0:ry1, rx0:rx1] = cv2.resize(fg, (rx1 - rx0, ry1 - ry0), interpolation=cv2.INTER_LINEAR) > 0
    return _largest_component(full, prefer=seed.sil)


def gather_evidence(mask: np.ndarray, box: tuple[float, float, float, float] | None, n_points: int,
                    occluders: np.ndarray | None = None, given: bool = False) -> Evidence:
    """Dense and sampled contours of a visible mask; stretches on the image border, along the
    box border or next to ``occluders`` (H, W bool: other things seen in front, e.g. the other
    objects' masks) are flagged occluded (the object may go on past them). ``given``: the mask
    came with the image (:attr:`Evidence.given`)."""
    if mask.sum() < MIN_MASK_PX:
        raise FineposeError(f"the object's mask has {int(mask.sum())} pixels (fewer than {MIN_MASK_PX}): too small to align")
    ys, xs = np.nonzero(mask)
    perimeter = int(max(64, 2 * (np.ptp(xs) + np.ptp(ys)) + 8))
    dense = mask_contour(mask, perimeter, box=box, border_px=CUT_BORDER_PX)
    sampled = mask_contour(mask, n_points, box=box, border_px=CUT_BORDER_PX)
    hidden = None
    if occluders is not None:
        hidden = hidden_region(occluders, mask)  # once for both contours
        dense.occluded |= pixel_values(hidden, dense.points)
        sampled.occluded |= pixel_values(hidden, sampled.points)
    return Evidence(mask=mask, dense=dense, sampled=sampled, box=box, hidden=hidden, given=given)


def extra_outline(ev: Evidence, spacing_px: float, holes: bool = True) -> tuple[Contour, np.ndarray] | None:
    """The outline of ``ev.mask`` beyond its largest region's outer boundary, resampled every
    ``spacing_px``: the outer boundaries of its other regions (label 0: pieces of the object that
    something in front cuts apart) and with ``holes`` the boundaries of the largest region's holes
    (label ``j + 1`` for hole ``j``), of :data:`MIN_LOOP_AREA_PX` or more; a loop's points
    consecutive, flagged occluded as the outer outline's are (image border, ``ev.box``,
    ``ev.hidden``). Returns the contour and each point's label (N,), or None if there is none."""
    _, pieces, inner = mask_boundaries(ev.mask, MIN_LOOP_AREA_PX)
    inner = inner if holes else []
    if not pieces and not inner:
        return None
    loops = [resample_closed(b + 0.5, max(8, int(round(closed_length(b) / spacing_px))))[0] for b in pieces + inner]
    pts = np.vstack(loops)
    occluded = border_flags(pts, ev.mask.shape, ev.box, CUT_BORDER_PX)
    if ev.hidden is not None:
        occluded |= pixel_values(ev.hidden, pts)
    labels = np.repeat([0] * len(pieces) + list(range(1, len(inner) + 1)), [len(p) for p in loops]).astype(float)
    return Contour(pts, np.concatenate([tangent_angles(p, 2) for p in loops]), occluded), labels


def sobel_xy(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3x3 Sobel derivatives (x, y) of a grey image as float32 (H, W) each."""
    import cv2

    return cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)


class EdgeMap:
    """Image edges (Canny) with their orientation, for a fit score that does not trust the mask:
    the share of a projected contour backed by an image edge running the same way."""

    def __init__(self, image: np.ndarray, low: int = 40, high: int = 100, window: tuple[int, int, int, int] | None = None):
        """``window = (x0, y0, x1, y1)`` limits the work to that part of the image (elsewhere: no edges)."""
        import cv2

        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        x0, y0, x1, y1 = _clip_window(window, gray.shape[1], gray.shape[0])
        self.offset = np.array([x0, y0])
        gray = cv2.GaussianBlur(np.ascontiguousarray(gray[y0:y1, x0:x1]), (0, 0), 1.0)
        edges = cv2.Canny(gray, low, high, L2gradient=True)
        gx, gy = sobel_xy(gray)
        self.angle = np.arctan2(gy, gx)  # gradient direction, i.e. the edge normal
        self.gradient = np.stack([gx, gy], axis=-1)
        self.magnitude = np.hypot(gx, gy)
        dist, labels = cv2.distanceTransformWithLabels((edges == 0).astype(np.uint8), cv2.DIST_L2, 3,
                                                       labelType=cv2.DIST_LABEL_PIXEL)
        self.dist = dist
        ys, xs = np.nonzero(edges)
        # Label k (1-based) is the k-th edge pixel in row-major order.
        self.label_xy = np.zeros((labels.max() + 1, 2), int)
        self.label_xy[labels[ys, xs]] = np.column_stack([xs, ys])
        self.labels = labels
        self.edges = edges > 0
        if not ys.size:
            self.dist[:] = np.inf  # no edge anywhere (the labels then point nowhere)
        self._trees: dict[tuple[int, int, int, int], tuple] = {}

    def orientation_agreement(self, points: np.ndarray, directions: np.ndarray, tolerance_px: int = 1,
                              min_magnitude: float = 10.0) -> float:
        """Mean over ``points`` (N, 2; integer pixel coordinates of the image) of the best
        |cos| between ``directions`` (N, 2; unit gradient directions there, e.g. of a rendering)
        and this image's gradient within ``tolerance_px`` (the image's gradient counted only where
        its magnitude is at least ``min_magnitude``; Sobel of the blurred grey image). 0..1: the
        template similarity of LINE-MOD, without its orientation quantisation."""
        if len(points) == 0:
            return 0.0
        h, w = self.magnitude.shape
        xs = points[:, 0].astype(int) - int(self.offset[0])
        ys = points[:, 1].astype(int) - int(self.offset[1])
        best = np.zeros(len(points))
        for dy in range(-tolerance_px, tolerance_px + 1):
            for dx in range(-tolerance_px, tolerance_px + 1):
                yy, xx = ys + dy, xs + dx
                inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
                yy, xx = np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)
                mag = self.magnitude[yy, xx]
                cos = np.abs((self.gradient[yy, xx] * directions).sum(axis=1)) / np.maximum(mag, 1e-6)
                best = np.maximum(best, np.where(inside & (mag >= min_magnitude), cos, 0.0))
        return float(best.mean())

    def points_in(self, x0: int, y0: int, x1: int, y1: int, angle_weight_px: float = 6.0):
        """Edge pixels of a window (image coordinates) as a k-d tree over (x, y, a cos 2n, a sin 2n)
        with n the edge normal angle (edges have no direction, hence the doubled angle). Returns
        (tree, points, normals); cached per window."""
        key = (x0, y0, x1, y1)
        if key not in self._trees:
            ox, oy = self.offset
            h, w = self.edges.shape
            x0c, y0c, x1c, y1c = max(x0 - ox, 0), max(y0 - oy, 0), min(x1 - ox, w), min(y1 - oy, h)
            ys, xs = np.nonzero(self.edges[y0c:max(y1c, y0c), x0c:max(x1c, x0c)])
            xs, ys = xs + x0c, ys + y0c
            a = self.angle[ys, xs]
            pts = np.column_stack([xs + ox + 0.5, ys + oy + 0.5])
            normals = np.column_stack([np.cos(a), np.sin(a)])
            feat = np.column_stack([pts, angle_weight_px * np.cos(2 * a), angle_weight_px * np.sin(2 * a)])
            from scipy.spatial import cKDTree

            self._trees = {key: (cKDTree(feat) if len(feat) else None, pts, normals)}
        return self._trees[key]

    def support(self, points: np.ndarray, normals: np.ndarray, radius_px: float = 2.0, max_angle_deg: float = 30.0) -> float:
        """Share of ``points`` (N, 2 px) with an edge within ``radius_px`` whose normal is within
        ``max_angle_deg`` of the point's normal (either sign)."""
        if len(points) == 0:
            return 0.0
        h, w = self.dist.shape
        ij = np.floor(points).astype(int) - self.offset
        ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
        hit = np.zeros(len(points), bool)
        ii = ij[ok]
        near = self.dist[ii[:, 1], ii[:, 0]] <= radius_px
        xy = self.label_xy[self.labels[ii[:, 1], ii[:, 0]]]
        a = self.angle[xy[:, 1], xy[:, 0]]
        n = normals[ok]
        cos = np.abs(np.cos(a) * n[:, 0] + np.sin(a) * n[:, 1])
        hit[np.nonzero(ok)[0]] = near & (cos >= np.cos(np.radians(max_angle_deg)))
        return float(hit.mean())


def junction_stretches(mask: np.ndarray, edges: EdgeMap, corner_span_px: int = 4, corner_deg: float = 35.0,
                       fit_px: int = 14, extend_px: int = 14, clear_px: float = 2.5, min_support: float = 0.7,
                       min_run_px: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Stretches of a mask's outline that end in a T-junction: at a corner of the outline an image
    edge runs on past it, continuing the stretch's own course (its last ``fit_px`` boundary pixels,
    extrapolated as a parabola), out where the mask is not — the mark of something in front whose
    outline cut the object's off there (an occluder nobody segmented); the object's own outline
    turns at its corners and the edge ends with it.

    Args:
        mask: (H, W) bool, the object's visible mask (its largest region's outer boundary is used).
        edges: the image's :class:`EdgeMap` (covering the mask and a margin around it).
        corner_span_px, corner_deg: a corner turns the outline by at least ``corner_deg`` between
            the chords ``corner_span_px`` boundary pixels before and after it (local maxima).
        fit_px, extend_px: boundary pixels fitted on each side of a corner, pixels extrapolated
            past it.
        clear_px: only extrapolated points at least this far from the mask count (along a smooth
            curve the tangent stays near the outline's own edge for a while).
        min_support: share of those points an image edge must back (within 1.5 px, its normal
            within 25 deg of the extrapolated course's): :meth:`EdgeMap.support`.
        min_run_px: shorter stretches are left alone.

    Returns:
        ``(points, flags)``: the outline's boundary pixel centres (N, 2) px and (N,) bool, True on
        the stretches (each from its junction corner to the neighbouring corner).
    """
    import cv2
    from scipy.ndimage import maximum_filter1d

    outer, _, _ = mask_boundaries(mask)
    pts = outer.astype(np.float64) + 0.5
    n = len(pts)
    flags = np.zeros(n, bool)
    if n < 4 * fit_px:
        return pts, flags
    H, W = mask.shape
    clear = cv2.distanceTransform(np.where(mask, 0, 255).astype(np.uint8), cv2.DIST_L2, 5)
    i = np.arange(n)
    ahead, behind = pts[(i + corner_span_px) % n] - pts, pts - pts[(i - corner_span_px) % n]
    turn = np.degrees(np.abs(np.arctan2(ahead[:, 0] * behind[:, 1] - ahead[:, 1] * behind[:, 0], (ahead * behind).sum(1))))
    peak = maximum_filter1d(turn, 4 * corner_span_px + 1, mode="wrap")
    corners: list[int] = []
    for c in np.nonzero((turn >= corner_deg) & (turn >= peak))[0]:
        if not corners or c - corners[-1] > 2 * corner_span_px:
            corners.append(int(c))
    if len(corners) >= 2 and corners[-1] - corners[0] > n - 2 * corner_span_px:
        corners.pop()
    if len(corners) < 2:
        return pts, flags
    s_ext = np.arange(1.0, extend_px + 1.0)
    for ci, c in enumerate(corners):
        for side in (-1, 1):  # the stretch before the corner (continued forwards), the one after it (backwards)
            near = pts[(c + side * np.arange(2, 2 + fit_px)) % n]  # nearest the corner first
            along = pts[c] - near[-1]
            length = np.linalg.norm(along)
            if length < 1e-6:
                continue
            d = along / length
            nrm = np.array([-d[1], d[0]])
            s, t = (near - pts[c]) @ d, (near - pts[c]) @ nrm
            a2, a1, a0 = np.linalg.lstsq(np.column_stack([s ** 2, s, np.ones_like(s)]), t, rcond=None)[0]
            q = pts[c] + s_ext[:, None] * d + (a2 * s_ext ** 2 + a1 * s_ext + a0)[:, None] * nrm
            course = d[None] + (2 * a2 * s_ext + a1)[:, None] * nrm[None]
            normals = np.column_stack([-course[:, 1], course[:, 0]]) / np.linalg.norm(course, axis=1, keepdims=True)
            ij = np.floor(q).astype(int)
            inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < W) & (ij[:, 1] < H)
            far = np.zeros(len(q), bool)
            far[inside] = clear[ij[inside, 1], ij[inside, 0]] >= clear_px
            if far.sum() < extend_px / 2 or edges.support(q[far], normals[far], 1.5, 25.0) < min_support:
                continue
            run = ((corners[(ci + side) % len(corners)] - c) * side) % n
            if run - 1 >= min_run_px:
                flags[(c + side * np.arange(1, run)) % n] = True
    return pts, flags


def junction_occluders(mask: np.ndarray, edges: EdgeMap, known: np.ndarray | None = None, width_frac: float = 0.3,
                       min_width_px: float = 8.0, **stretch_options) -> np.ndarray | None:
    """(H, W) bool: where something nobody segmented may hide the object — the band outside
    ``mask`` within ``width_frac`` x sqrt(mask area) (at least ``min_width_px``) of its
    :func:`junction_stretches`, those in ``known`` (H, W bool: where the outline is flagged
    hidden already, e.g. :func:`~finepose.render.contour.hidden_region` of the other objects'
    masks) and on the image border left out; None where the outline has no others. For
    ``occluders``."""
    import cv2

    pts, flags = junction_stretches(mask, edges, **stretch_options)
    flags &= ~border_flags(pts, mask.shape, None, CUT_BORDER_PX)
    if known is not None:
        flags &= ~pixel_values(np.asarray(known, bool), pts)
    if not flags.any():
        return None
    seeds = np.zeros(mask.shape, bool)
    ij = np.floor(pts[flags]).astype(int)
    seeds[ij[:, 1], ij[:, 0]] = True
    dist = cv2.distanceTransform(np.where(seeds, 0, 255).astype(np.uint8), cv2.DIST_L2, 5)
    return (dist <= max(min_width_px, width_frac * np.sqrt(mask.sum()))) & ~mask


def lambertian_fit(colours: np.ndarray, normals: np.ndarray, albedo: np.ndarray | None = None) -> np.ndarray:
    """The colours (N, 3) that one light best explains at surface points of camera-frame
    ``normals`` (N, 3) seen as ``colours`` (N, 3): ``albedo * (a + n . L)`` with the ambient ``a``
    and the light ``L`` shared by the three channels and fitted by least squares for ``albedo``
    (N, 3, a model's colours); for a model without colours (``albedo`` None), whose one albedo is
    unknown, ``a_c + n . L_c`` per channel."""
    B = np.column_stack([np.ones(len(normals)), normals])
    if albedo is None:
        sol, *_ = np.linalg.lstsq(B, colours, rcond=None)
        return np.clip(B @ sol, 0.0, None)
    A = np.concatenate([albedo[:, c:c + 1] * B for c in range(3)])
    sol, *_ = np.linalg.lstsq(A, np.concatenate([colours[:, c] for c in range(3)]), rcond=None)
    return albedo * np.clip(B @ sol, 0.0, None)[:, None]


class PhotoImage:
    """The image blurred (``sigma_px``) as float RGB with its spatial gradients, sampled with
    bilinear interpolation: the photometric evidence for models with colours. ``window = (x0, y0,
    x1, y1)`` limits the work to that part of the image (samples outside it repeat its border)."""

    def __init__(self, image: np.ndarray, sigma_px: float = 2.0, window: tuple[int, int, int, int] | None = None):
        import cv2

        x0, y0, x1, y1 = _clip_window(window, image.shape[1], image.shape[0])
        self.offset = np.array([x0, y0], np.float32)
        img = cv2.GaussianBlur(image[y0:y1, x0:x1].astype(np.float32), (0, 0), sigma_px)
        self.img = img
        self.gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        self.gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0

    def sample(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Colours (N, 3), x- and y-gradients (N, 3) at image points ``uv`` (N, 2) in px."""
        import cv2

        # Pixel (i, j) has its centre at (i + 0.5, j + 0.5): remap samples at integer centres.
        mx = (uv[:, 0] - 0.5 - self.offset[0]).astype(np.float32).reshape(1, -1)
        my = (uv[:, 1] - 0.5 - self.offset[1]).astype(np.float32).reshape(1, -1)
        out = [cv2.remap(a, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3) for a in (self.img, self.gx, self.gy)]
        return out[0], out[1], out[2]
