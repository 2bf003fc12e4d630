"""Identification and coarse pose from exemplars (thesis §3.2.1, SPEC §5): for an image region, the
ranked (object, exemplar, roll) hypotheses and an initial 6-DoF pose for each, whose translation
comes from the region's position and size through K."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from finepose.coarse.library import Library, hog_features, square_crop
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.geometry.viewpoint import Viewpoint, viewpoint_to_pose

DEFAULT_ROLLS_DEG = tuple(range(-40, 41, 10))


@dataclass
class Hypothesis:
    """One way to explain a region: object, exemplar index, roll (deg), LDA score and the pose;
    for an articulated object, the joint values (name -> rad / mm) its exemplar shows."""

    obj_id: int
    exemplar: int
    roll_deg: float
    score: float
    pose: Pose
    joints: dict[str, float] | None = None

    @property
    def start(self) -> "Pose | tuple[Pose, dict[str, float]]":
        """The hypothesis as a start of :func:`finepose.fine.refine` (``other_starts``): its pose,
        with its joint values for an articulated object."""
        return self.pose if self.joints is None else (self.pose, self.joints)

    def record(self) -> dict:
        """What an estimate made from it keeps in ``extra``: ``exemplar``, ``roll_deg`` and, for
        an articulated object, ``joints``."""
        out = {"exemplar": self.exemplar, "roll_deg": self.roll_deg}
        if self.joints is not None:
            out["joints"] = self.joints
        return out


def exemplar_pose(library: Library, exemplar: int, roll_deg: float, camera: Camera, box: Sequence[float]) -> Pose:
    """The pose that shows exemplar ``exemplar`` turned by ``roll_deg`` filling ``box`` (x, y, w, h)."""
    x, y, w, h = (float(v) for v in box)
    side = max(w, h, 1.0)
    dist = float(library.side_distance[exemplar]) * (camera.fx / library.focal_px) / side
    r = np.radians(roll_deg)
    c, s = np.cos(r), np.sin(r)
    off = np.array([[c, -s], [s, c]]) @ library.center_offset[exemplar] * side
    origin_px = np.array([x + w / 2.0, y + h / 2.0]) + off
    ray = camera.pixel_rays(origin_px[None])[0]
    vp = Viewpoint(float(library.azimuth_deg[exemplar]), float(library.elevation_deg[exemplar]), float(roll_deg), dist)
    return viewpoint_to_pose(vp, ray=ray)


def segment_in_box(image: np.ndarray, box: Sequence[float], iterations: int = 4, max_side_px: int = 160) -> np.ndarray:
    """The object's mask (H, W) inside ``box`` by GrabCut initialised with the box alone."""
    import cv2

    H, W = image.shape[:2]
    x, y, w, h = (float(v) for v in box)
    m = 0.25 * max(w, h) + 4
    x0, y0 = int(max(x - m, 0)), int(max(y - m, 0))
    x1, y1 = int(min(x + w + m + 1, W)), int(min(y + h + m + 1, H))
    roi = image[y0:y1, x0:x1]
    s = min(1.0, max_side_px / max(roi.shape[:2]))
    small = cv2.resize(roi, (max(1, round(roi.shape[1] * s)), max(1, round(roi.shape[0] * s))), interpolation=cv2.INTER_AREA)
    rect = (int((x - x0) * s), int((y - y0) * s), max(1, int(w * s)), max(1, int(h * s)))
    lab = np.zeros(small.shape[:2], np.uint8)
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's process-wide RNG
    try:
        cv2.grabCut(small, lab, rect, np.zeros((1, 65)), np.zeros((1, 65)), iterations, cv2.GC_INIT_WITH_RECT)
        fg = np.isin(lab, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    except cv2.error:
        fg = np.zeros_like(lab)
    out = np.zeros((H, W), bool)
    out[y0:y1, x0:x1] = cv2.resize(fg, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST) > 0
    if out.sum() < 20:  # nothing found: the box itself
        out[int(y):int(y + h) + 1, int(x):int(x + w) + 1] = True
    return out


def library_rolls(library: Library) -> tuple[float, ...]:
    """The rolls to try by default: -40..40 deg for upper-hemisphere libraries (upright objects, a
    level-ish camera), every 10 deg round for whole-sphere ones."""
    from finepose.coarse.library import full_sphere

    return tuple(float(r) for r in range(0, 360, 10)) if full_sphere(library.views) else tuple(float(r) for r in DEFAULT_ROLLS_DEG)


def zscore(x: np.ndarray) -> np.ndarray:
    """``x`` less its mean over its standard deviation (all elements): scores of different kinds
    made comparable before they are weighed and summed."""
    return (x - x.mean()) / (x.std() + 1e-9)


def box_variants(box: Sequence[float], grow: float = 0.25, shrink: float = 0.1) -> list[tuple[float, float, float, float]]:
    """The region ``box`` (x, y, w, h) and the boxes with one side pushed out by ``grow`` or pulled
    in by ``shrink`` of the box's extent that way, or two adjacent sides pushed out (13 in all, the
    box itself first): a proposal's mask may miss a part of the object that something hides (often
    at a corner) or take in a bit of a neighbour, and the exemplars must fill the object's whole
    box. (Chosen on 50 synthetic LM-O images apart from the test scenes, 172 objects with a
    proposal: a hypothesis within 20 deg among the best 3 for 44% with the box alone, 61% with
    the 9 one-side boxes, 64% with the corners too; grow 0.15 / 0.4 gave 56 / 58%, shrink 0.2 56%,
    two grow steps 0.2 and 0.45 60%.)"""
    x, y, w, h = (float(v) for v in box)
    out = [(x, y, w, h)]
    for f in (grow, -shrink):
        out += [(x - f * w, y, w * (1 + f), h), (x, y, w * (1 + f), h), (x, y - f * h, w, h * (1 + f)), (x, y, w, h * (1 + f))]
    g = grow
    out += [(x - g * w, y - g * h, w * (1 + g), h * (1 + g)), (x, y - g * h, w * (1 + g), h * (1 + g)),
            (x - g * w, y, w * (1 + g), h * (1 + g)), (x, y, w * (1 + g), h * (1 + g))]
    return out


def colour_layout_distance(query: np.ndarray, exemplars: np.ndarray, lightness_weight: float = 0.0) -> np.ndarray:
    """Mean squared Lab difference (Q, E) between colour layouts ``query`` (Q, P, 4) and
    ``exemplars`` (E, P, 4) (:func:`~finepose.coarse.library.cells_to_lab`: L, a, b and cover per
    cell) over the cells both cover, each cell weighed by the product of the covers; lightness
    differences count ``lightness_weight`` as much as the chroma's (the scene's light is not the
    library's). Pairs that share no covered cell get the largest distance found."""
    wq, we = query[..., 3], exemplars[..., 3]
    lw = np.array([lightness_weight, 1.0, 1.0], np.float32)
    cq, ce = query[..., :3], exemplars[..., :3]
    # sum_p wq we |cq - ce|^2_lw expanded into three matrix products.
    # (Channels of weight 0 — the lightness by default — are left out of the cross term.)
    num = (wq * (cq ** 2 @ lw)) @ we.T + wq @ (we * (ce ** 2 @ lw)).T - 2.0 * sum(
        (wq * cq[..., c]) @ (we * ce[..., c]).T * lw[c] for c in range(3) if lw[c])
    den = wq @ we.T
    d = np.where(den > 1e-3, np.maximum(num, 0.0) / np.maximum(den, 1e-3), np.nan)
    return np.nan_to_num(d, nan=np.nanmax(d) if np.isfinite(d).any() else 0.0)


def coarse_hypotheses(
    library: Library,
    image: np.ndarray,
    camera: Camera,
    box: Sequence[float],
    obj_ids: Sequence[int] | None = None,
    rolls_deg: Sequence[float] | None = None,
    top_k: int = 5,
    mask: np.ndarray | None = None,
    silhouette_weight: float = 0.0,
    iou_weight: float = 1.5,
    appearance_weight: float = 1.0,
    colour_layout_weight: float = 1.0,
    layout_lightness_weight: float = 0.0,
    min_separation_deg: float = 20.0,
    box_search: bool = False,
    view_scores: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    view_weight: float = 3.0,
) -> list[Hypothesis]:
    """Score the region ``box`` of ``image`` against the exemplars (of ``obj_ids``, default all) at
    every roll (``rolls_deg``, default :func:`library_rolls`), best first. A roll is tried by turning
    the image crop back, not by rendering.

    The score sums, each z-scored over all (exemplar, roll) pairs: ``appearance_weight`` x the
    whitened-HOG LDA score of the grey crop and, with the object's ``mask`` (then the crop is cut out
    on black, as the exemplars are rendered), ``silhouette_weight`` x the cosine similarity of the
    mask's HOG with the exemplar silhouettes' and ``iou_weight`` x the IoU of the mask with the
    exemplar silhouettes (32 px square crops) and ``colour_layout_weight`` x the closeness of the
    masked crop's colour layout to the exemplar's (:func:`colour_layout_distance` of 16 x 16
    cells, chroma only unless ``layout_lightness_weight``; measured with the true visible masks and
    the box search, a view within 20 deg of the truth among the best 3 on 538 synthetic LM-O
    targets apart from the test scenes for 78% without it, 82% with weight 1 (0.7 / 1.5: 81 /
    81%; lightness at 0.25 / 1 of the chroma: worse), on real LM-O with the box tier's GrabCut masks
    34% -> 41%: the exemplars' grey HOG and outline do not see which side of an object shows
    which colour). Hypotheses of one object (and, for articulated
    objects, one configuration) whose rotations lie within
    ``min_separation_deg`` of a better one are left out, so that the few returned cover
    different explanations rather than neighbouring views of one. (Defaults measured on LM-O, box tier with the
    GrabCut mask of :func:`segment_in_box`: a hypothesis within 30 deg among the best 3 for 59% of
    targets, against 48% with appearance and silhouette HOG alone.)

    ``box_search``: the object may fill a box other than ``box`` (see :func:`box_variants`): every
    variant is scored, z-scored together, and each hypothesis's pose fills its own box. (Measured
    on the first 50 synthetic LM-O test images, the 157 objects with a proposal of mask IoU >= 0.5:
    a hypothesis within 20 deg of the truth first for 44% -> 54%, among the best 3 for 54% -> 69%
    with the 9 one-side boxes — as with the true visible box, 69%; for the 13 boxes see
    :func:`box_variants`.)

    ``view_scores``: a learned view score (:class:`~finepose.cnn.views.ViewScorer`), called with
    the masked region's colour crops (R, crop_px, crop_px, 3) turned by each roll and their masks
    (R, crop_px, crop_px); its (R, E) log-probabilities of the library's exemplars join the score,
    z-scored, times ``view_weight`` (the same for every box variant: the network sees the region's
    own box). Needs ``mask`` and a colour image."""
    import cv2

    from finepose.coarse.library import LAYOUT_CELLS, SIL_PX, cells_to_lab, colour_cells

    rolls = library_rolls(library) if rolls_deg is None else tuple(float(r) for r in rolls_deg)
    allowed = np.ones(len(library), bool) if obj_ids is None else np.isin(library.obj_ids, list(obj_ids))
    idx = np.nonzero(allowed)[0]
    if len(idx) == 0:
        return []
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    m8 = None
    if mask is not None:
        gray = np.where(mask, gray, 0).astype(np.uint8)
        m8 = mask.astype(np.uint8) * 255
    W, b = library.lda_w[idx], library.lda_b[idx]
    S = library.hog_sil[idx]
    S = S / np.maximum(np.linalg.norm(S, axis=1, keepdims=True), 1e-9)
    X = library.silhouettes[idx].astype(np.float32)
    X_area = X.sum(axis=1)
    n = library.crop_px
    # Content turned by +roll (x towards y) is undone by turning it back: cv2's positive angle.
    turns = [cv2.getRotationMatrix2D((n / 2.0, n / 2.0), float(r), 1.0) for r in rolls]
    turns_s = [cv2.getRotationMatrix2D((SIL_PX / 2.0, SIL_PX / 2.0), float(r), 1.0) for r in rolls]
    boxes = box_variants(box) if box_search else [tuple(float(v) for v in box)]
    # Every roll of every box's crop at once: one HOG stack and one product with the classifiers.
    B, R = len(boxes), len(rolls)

    def turned_crops(img: np.ndarray, size: int, rots: Sequence[np.ndarray], bxs: Sequence = boxes) -> np.ndarray:
        crops = [square_crop(img, bx, size) for bx in bxs]  # each box cropped once, turned per roll
        return np.stack([cv2.warpAffine(c, M, (size, size), flags=cv2.INTER_LINEAR) for c in crops for M in rots])

    turned = turned_crops(gray, n, turns)
    scores = appearance_weight * zscore((hog_features(turned) @ W.T + b).reshape(B, R, -1))  # (boxes, rolls, exemplars)
    if m8 is not None:
        if silhouette_weight:
            st = hog_features(turned_crops(m8, n, turns))
            sil = (st / np.maximum(np.linalg.norm(st, axis=1, keepdims=True), 1e-9)) @ S.T
            scores = scores + silhouette_weight * zscore(sil.reshape(B, R, -1))
        if iou_weight:
            iou = _silhouette_ious(turned_crops(m8, SIL_PX, turns_s), X, X_area)
            scores = scores + iou_weight * zscore(iou.reshape(B, R, -1))
        # Objects without colours (grey everywhere) have no layout to compare: left at the mean.
        ids = library.obj_ids[idx]
        coloured = np.isin(ids, list(library.colors))
        if colour_layout_weight and image.ndim == 3 and coloured.any():
            # The cells of each box's crop turned per roll (turning is linear, so cells may be).
            cells = colour_cells(np.stack([square_crop(image, bx, n) for bx in boxes]), np.stack([square_crop(m8, bx, n) for bx in boxes]))
            turns_c = [cv2.getRotationMatrix2D(((LAYOUT_CELLS - 1) / 2.0, (LAYOUT_CELLS - 1) / 2.0), float(r), 1.0) for r in rolls]
            query = cells_to_lab(np.stack([cv2.warpAffine(c, M, (LAYOUT_CELLS, LAYOUT_CELLS), flags=cv2.INTER_LINEAR) for c in cells for M in turns_c]))
            d = np.zeros((B, R, len(idx)), np.float32)
            d[..., coloured] = colour_layout_distance(query, library.colour_layouts[idx[coloured]], layout_lightness_weight).reshape(B, R, -1)
            # Z-scored per object: the layout ranks an object's views, not the objects (a textured
            # object's layouts differ more from any crop than a plain one's; synthetic YCB, z-scored
            # over all objects together: identification 0.299 -> 0.274).
            layout = np.zeros((B, R, len(idx)))
            for o in np.unique(ids[coloured]):
                layout[..., ids == o] = zscore(-d[..., ids == o])
            scores = scores + colour_layout_weight * layout
    if view_scores is not None and view_weight and m8 is not None and image.ndim == 3:
        vs = region_view_log_probs(library, image, box, mask, view_scores, rolls)[:, idx]
        scores = scores + view_weight * zscore(np.broadcast_to(vs[None], (B, R, len(idx))))
    out: list[Hypothesis] = []
    cos_sep = np.cos(np.radians(min_separation_deg))
    flat = -scores.ravel()
    m = min(max(50 * top_k, 200), flat.size)
    best = np.argpartition(flat, m - 1)[:m] if m < flat.size else np.arange(flat.size)
    for k in best[np.lexsort((best, flat[best]))]:  # best first, ties by index
        bi, ri, j = np.unravel_index(k, scores.shape)
        e, roll = int(idx[j]), rolls[ri]
        h = Hypothesis(int(library.obj_ids[e]), e, roll, float(scores[bi, ri, j]), exemplar_pose(library, e, roll, camera, boxes[bi]),
                       library.exemplar_joints(e))
        # cos of the angle between rotations A and B is (trace(A B^T) - 1) / 2.
        if any(o.obj_id == h.obj_id and o.joints == h.joints and (np.trace(o.pose.R @ h.pose.R.T) - 1) / 2 > cos_sep for o in out):
            continue
        out.append(h)
        if len(out) >= top_k:
            break
    return out


def region_view_log_probs(library: Library, image: np.ndarray, box: Sequence[float], mask: np.ndarray,
                          view_scores: Callable[[np.ndarray, np.ndarray], np.ndarray],
                          rolls_deg: Sequence[float] | None = None) -> np.ndarray:
    """(R, E) a view network's log-probabilities (``view_scores``, see :func:`coarse_hypotheses`)
    of the library's exemplars for the region ``box`` (x, y, w, h) of colour ``image`` cut out by
    ``mask`` (H, W bool), its ``library.crop_px`` square crop turned by each of ``rolls_deg``
    (default :func:`library_rolls`)."""
    import cv2

    rolls = library_rolls(library) if rolls_deg is None else tuple(float(r) for r in rolls_deg)
    n = library.crop_px
    bx = tuple(float(v) for v in box)
    turns = [cv2.getRotationMatrix2D((n / 2.0, n / 2.0), float(r), 1.0) for r in rolls]
    rgb, m8 = square_crop(image, bx, n), square_crop(mask.astype(np.uint8) * 255, bx, n)
    return view_scores(np.stack([cv2.warpAffine(rgb, M, (n, n), flags=cv2.INTER_LINEAR) for M in turns]),
                       np.stack([cv2.warpAffine(m8, M, (n, n), flags=cv2.INTER_LINEAR) for M in turns]))


def _silhouette_ious(crops: np.ndarray, X: np.ndarray, X_area: np.ndarray) -> np.ndarray:
    """IoU (Q, E) of mask crops (Q, SIL_PX, SIL_PX) uint8 0/255 with exemplar silhouettes ``X``
    (E, SIL_PX * SIL_PX) float 0/1 of areas ``X_area`` (E,)."""
    q = (crops > 127).reshape(len(crops), -1).astype(np.float32)
    inter = q @ X.T
    return inter / np.maximum(X_area[None] + q.sum(axis=1, keepdims=True) - inter, 1.0)


def silhouette_fit(library: Library, mask: np.ndarray, box: Sequence[float], obj_ids: Sequence[int] | None = None,
                   rolls_deg: Sequence[float] | None = None) -> float:
    """How well any exemplar silhouette of ``obj_ids`` (default every object) explains the region's
    ``mask`` (H, W bool) in ``box`` (x, y, w, h): the best IoU (0..1) of the mask with the exemplar
    silhouettes, both in the 32 px square crop of the box, over every roll (``rolls_deg``, default
    :func:`library_rolls`). A region that no view of any candidate outlines — a shape that is not
    one of the objects, or a patch of background — scores low (measured on 30 synthetic images
    each, a proposal's fit against whether it covers an object: ROC AUC 0.68 (YCB meshes) and 0.72
    (LM-O models), its own score 0.80 and 0.77, the two together better than either)."""
    import cv2

    from finepose.coarse.library import SIL_PX

    rolls = library_rolls(library) if rolls_deg is None else tuple(float(r) for r in rolls_deg)
    idx = np.nonzero(np.ones(len(library), bool) if obj_ids is None else np.isin(library.obj_ids, list(obj_ids)))[0]
    if len(idx) == 0 or not mask.any():
        return 0.0
    X = library.silhouettes[idx].astype(np.float32)
    crop = square_crop(mask.astype(np.uint8) * 255, tuple(float(v) for v in box), SIL_PX)
    turned = np.stack([cv2.warpAffine(crop, cv2.getRotationMatrix2D((SIL_PX / 2.0, SIL_PX / 2.0), r, 1.0), (SIL_PX, SIL_PX),
                                      flags=cv2.INTER_LINEAR) for r in rolls])
    return float(_silhouette_ious(turned, X, X.sum(axis=1)).max())
