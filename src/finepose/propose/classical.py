"""Classical region proposals (thesis §3.2.1, SPEC §4): SLIC superpixels described by colour,
texture and shape cues; per object, the log-likelihood ratio of its colour GMM (from the library's
rendered views) against a background GMM fitted to the image itself; windows at the sizes the
object can have in this camera that stand out in that ratio; and in each window GrabCut (GMM
unaries, contrast-sensitive Potts pairwise term, graph cut, iterated) for the region's mask.

Needs no network and no training images; it works where the objects' colours set them apart from
their surroundings (measured in docs/measurements.md: well on synthetic scenes, weakly on LM-O's
clutter of similarly coloured objects).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from finepose.coarse.library import Library, fit_gmm, gmm_log_likelihood
from finepose.errors import FineposeError
from finepose.evaluate.metrics import box_iou
from finepose.geometry.camera import Camera
from finepose.propose.proposal import Proposal, mask_box, mask_iou

LLR_CLIP = 8.0


@dataclass
class Superpixels:
    """SLIC superpixels of an image and their cues.

    ``labels`` (H, W) int32 in 0..n-1; per superpixel ``lab_mean`` and ``lab_std`` (n, 3) Lab
    colour, ``texture`` (n,) mean gradient magnitude (grey levels per px), ``area_px`` (n,),
    ``centroid`` (n, 2) x, y in px and ``compactness`` (n,) area over bounding-box area."""

    labels: np.ndarray
    lab_mean: np.ndarray
    lab_std: np.ndarray
    texture: np.ndarray
    area_px: np.ndarray
    centroid: np.ndarray
    compactness: np.ndarray

    def __len__(self) -> int:
        return len(self.area_px)

    @property
    def features(self) -> np.ndarray:
        """(n, 8): Lab mean, Lab std, texture, compactness."""
        return np.column_stack([self.lab_mean, self.lab_std, self.texture, self.compactness])

    def paint(self, values: np.ndarray) -> np.ndarray:
        """A per-superpixel value (n,) spread over its pixels: (H, W) float32."""
        return np.asarray(values, np.float32)[self.labels]


def slic_superpixels(image: np.ndarray, region_px: int = 16, ruler: float = 10.0, iterations: int = 5) -> Superpixels:
    """SLICO superpixels of an RGB image (H, W, 3) uint8 of about ``region_px`` square, with cues."""
    import cv2

    if image.ndim != 3 or image.shape[2] != 3:
        raise FineposeError(f"image: expected (H, W, 3) RGB, got shape {image.shape}")
    lab_img = cv2.cvtColor(image, cv2.COLOR_RGB2LAB)
    slic = cv2.ximgproc.createSuperpixelSLIC(lab_img, cv2.ximgproc.SLICO, int(region_px), float(ruler))
    slic.iterate(int(iterations))
    slic.enforceLabelConnectivity(max(4, region_px * region_px // 8))
    labels = slic.getLabels().astype(np.int32)
    # Labels may have gaps after the connectivity step: make them 0..n-1.
    _, labels = np.unique(labels, return_inverse=True)
    labels = labels.reshape(image.shape[:2]).astype(np.int32)
    n = int(labels.max()) + 1
    flat = labels.ravel()
    area = np.bincount(flat, minlength=n).astype(np.float64)
    lab = lab_img.reshape(-1, 3).astype(np.float64)
    mean = np.stack([np.bincount(flat, lab[:, c], n) for c in range(3)], 1) / area[:, None]
    sq = np.stack([np.bincount(flat, lab[:, c] ** 2, n) for c in range(3)], 1) / area[:, None]
    std = np.sqrt(np.maximum(sq - mean ** 2, 0.0))
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    texture = np.bincount(flat, grad.ravel().astype(np.float64), n) / area
    H, W = labels.shape
    ys, xs = np.divmod(np.arange(H * W), W)
    cx = np.bincount(flat, xs + 0.5, n) / area
    cy = np.bincount(flat, ys + 0.5, n) / area
    bx0 = np.full(n, W, np.int64)
    by0 = np.full(n, H, np.int64)
    bx1 = np.zeros(n, np.int64)
    by1 = np.zeros(n, np.int64)
    np.minimum.at(bx0, flat, xs)
    np.minimum.at(by0, flat, ys)
    np.maximum.at(bx1, flat, xs)
    np.maximum.at(by1, flat, ys)
    compact = area / ((bx1 - bx0 + 1) * (by1 - by0 + 1))
    return Superpixels(labels, mean, std, texture, area, np.column_stack([cx, cy]), compact)


def image_background_gmm(sp: Superpixels, n_components: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    """A colour GMM (Lab) of the whole image's superpixels, weighted by area: since the objects
    cover a small part of it, it is a background model adapted to this image's scene and light."""
    # Area weighting by repetition (scikit-learn's GMM takes no sample weights).
    reps = np.maximum(1, np.round(sp.area_px / max(np.median(sp.area_px), 1.0))).astype(int)
    return fit_gmm(np.repeat(sp.lab_mean, reps, axis=0), n_components, seed, reg_covar=4.0, samples_per_component=10)


def object_unaries(sp: Superpixels, library: Library, obj_ids: Sequence[int], background: Mapping[str, np.ndarray],
                   light_tolerance: float = 15.0, chroma_tolerance: float = 6.0) -> np.ndarray:
    """Per object and superpixel the colour log-likelihood ratio, object GMM over ``background``
    GMM, clipped to +-8: (len(obj_ids), n). The object models' lightness is widened by
    ``light_tolerance`` and their chroma (a, b) by ``chroma_tolerance`` (Lab units, one standard
    deviation): the library's colours come from renders whose light and camera are not the scene's
    (measured on LM-O: superpixel AUC object vs rest 0.69 without, 0.80 with 15 / 6). Objects without colours get 0 (no colour evidence)."""
    bg = gmm_log_likelihood(background, sp.lab_mean)
    out = np.zeros((len(obj_ids), len(sp)))
    for i, o in enumerate(obj_ids):
        g = library.colors.get(int(o))
        if g is None:
            continue
        cov = np.array(g["covariances"], np.float64).copy()
        cov[:, 0, 0] += light_tolerance ** 2
        cov[:, 1, 1] += chroma_tolerance ** 2
        cov[:, 2, 2] += chroma_tolerance ** 2
        ll = gmm_log_likelihood({"weights": g["weights"], "means": g["means"], "covariances": cov}, sp.lab_mean)
        out[i] = np.clip(ll - bg, -LLR_CLIP, LLR_CLIP)
    return out


def object_sides_px(camera: Camera, diameter_mm: float, depth_range_mm: tuple[float, float], n_scales: int = 5) -> list[int]:
    """Window sides (px) an object of ``diameter_mm`` can span at depths in ``depth_range_mm``: from
    0.55 f d / z_max (a thin object seen end-on, far) to f d / z_min, geometrically spaced."""
    f = 0.5 * (camera.fx + camera.fy)
    lo = 0.55 * f * diameter_mm / depth_range_mm[1]
    hi = f * diameter_mm / depth_range_mm[0]
    hi = min(hi, 0.9 * min(camera.width, camera.height))
    lo = max(12.0, min(lo, hi))
    return sorted({int(round(s)) for s in np.geomspace(lo, hi, n_scales)})


def superpixel_adjacency(labels: np.ndarray) -> np.ndarray:
    """Pairs (m, 2) of superpixel labels that touch (4-neighbourhood), each once, smaller first."""
    pairs = np.concatenate([
        np.stack([labels[:, :-1].ravel(), labels[:, 1:].ravel()], 1),
        np.stack([labels[:-1, :].ravel(), labels[1:, :].ravel()], 1),
    ])
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(np.sort(pairs, axis=1), axis=0)


def colour_regions(sp: Superpixels, evidence: np.ndarray, max_chromaticity_dist: float = 0.03,
                   min_area_px: int = 150, min_superpixels: int = 3) -> list[np.ndarray]:
    """Connected regions of one plain colour among the superpixels with positive ``evidence`` (n,):
    neighbours join when their mean chromaticities (r, g) / (r + g + b) differ by less than
    ``max_chromaticity_dist``, so that shading (which scales r, g and b together) keeps a curved
    surface in one region and two touching objects of different colours fall apart. Returns the
    superpixel indices of each region of ``min_area_px`` and ``min_superpixels`` or more (a single
    superpixel is a speck, or a mixture where two colours meet), largest first."""
    import cv2
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(sp)
    rgb = cv2.cvtColor(np.clip(sp.lab_mean, 0, 255).astype(np.uint8)[None], cv2.COLOR_LAB2RGB)[0].astype(np.float64)
    chroma = rgb[:, :2] / (rgb.sum(axis=1, keepdims=True) + 30.0)  # the offset damps dark, noisy hues
    pairs = superpixel_adjacency(sp.labels)
    fg = evidence > 0
    keep = fg[pairs[:, 0]] & fg[pairs[:, 1]] & (np.linalg.norm(chroma[pairs[:, 0]] - chroma[pairs[:, 1]], axis=1) < max_chromaticity_dist)
    e = pairs[keep]
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    out = []
    for c in np.unique(comp[fg]):
        idx = np.flatnonzero((comp == c) & fg)
        if len(idx) >= min_superpixels and sp.area_px[idx].sum() >= min_area_px:
            out.append(idx)
    out.sort(key=lambda idx: -sp.area_px[idx].sum())
    return out


def _box_sums(integral: np.ndarray, x0, y0, x1, y1) -> np.ndarray:
    return integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]


def candidate_windows(llr: np.ndarray, sides_px: Sequence[int], top_n: int = 2, stride_px: int = 4,
                      nms_iou: float = 0.3) -> list[tuple[tuple[float, float, float, float], float]]:
    """Square windows of the given sides that contain much of the object and little of what
    surrounds it: ``(box, score)``, best first, after non-maximum suppression at ``nms_iou``.

    With ``q = tanh(llr / 2)`` (in -1..1) per pixel of the log-likelihood ratio map ``llr`` (H, W),
    the score is (sum of q inside - sum of q in a ring a quarter side wide) / side: it grows with a
    window as long as the window gains object pixels, and the ring keeps it from straddling a larger
    region of the object's colour. (Measured against the mean-contrast score, on LM-O real and
    synthetic images: the best of 3 windows reaches box IoU >= 0.3 with the true box for 56% / 86% of
    objects instead of 32% / 79%.)"""
    import cv2

    H, W = llr.shape
    I = cv2.integral(np.tanh(llr.astype(np.float64) / 2.0))
    found: list[tuple[tuple[float, float, float, float], float]] = []
    for s in sides_px:
        s = int(min(s, W, H))
        r = max(2, s // 4)
        X0, Y0 = np.meshgrid(np.arange(0, W - s + 1, stride_px), np.arange(0, H - s + 1, stride_px))
        X1, Y1 = X0 + s, Y0 + s
        inside = _box_sums(I, X0, Y0, X1, Y1)
        ring = _box_sums(I, np.maximum(X0 - r, 0), np.maximum(Y0 - r, 0), np.minimum(X1 + r, W), np.minimum(Y1 + r, H)) - inside
        score = (inside - ring) / s
        for k in np.argsort(-score.ravel())[: 4 * top_n + 8]:
            iy, ix = np.unravel_index(k, score.shape)
            found.append(((float(X0[iy, ix]), float(Y0[iy, ix]), float(s), float(s)), float(score[iy, ix])))
    found.sort(key=lambda f: -f[1])
    kept: list[tuple[tuple[float, float, float, float], float]] = []
    for box, sc in found:
        if all(box_iou(box, k[0]) < nms_iou for k in kept):
            kept.append((box, sc))
        if len(kept) >= top_n:
            break
    return kept


def grabcut_region(image: np.ndarray, box: Sequence[float], prior: np.ndarray, iterations: int = 2,
                   max_side_px: int = 120) -> np.ndarray:
    """The object's mask (H, W) bool inside ``box`` (x, y, w, h) by GrabCut: outside the box (with a
    margin) is background, inside the pixels with a positive ``prior`` (H, W; e.g. a colour
    log-likelihood ratio) start as probable object and the rest as probable background; GrabCut then
    learns its own colour GMMs and cuts with its contrast-sensitive Potts term."""
    import cv2

    H, W = image.shape[:2]
    x, y, w, h = (float(v) for v in box)
    m = 0.15 * max(w, h) + 4
    x0, y0 = int(max(x - m, 0)), int(max(y - m, 0))
    x1, y1 = int(min(x + w + m, W)), int(min(y + h + m, H))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return np.zeros((H, W), bool)
    s = min(1.0, max_side_px / max(x1 - x0, y1 - y0))
    dsize = (max(1, round((x1 - x0) * s)), max(1, round((y1 - y0) * s)))
    small = cv2.resize(image[y0:y1, x0:x1], dsize, interpolation=cv2.INTER_AREA)
    pr = cv2.resize(prior[y0:y1, x0:x1].astype(np.float32), dsize, interpolation=cv2.INTER_LINEAR)
    inbox = np.zeros(small.shape[:2], bool)
    bx0, by0 = int((x - x0) * s), int((y - y0) * s)
    inbox[max(by0, 0):int((y + h - y0) * s) + 1, max(bx0, 0):int((x + w - x0) * s) + 1] = True
    lab = np.full(small.shape[:2], cv2.GC_BGD, np.uint8)
    lab[inbox] = cv2.GC_PR_BGD
    lab[inbox & (pr > 0)] = cv2.GC_PR_FGD
    if not np.any(lab == cv2.GC_PR_FGD):
        return np.zeros((H, W), bool)
    if not np.any(lab == cv2.GC_BGD):
        lab[0, :] = cv2.GC_BGD
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's process-wide RNG
    try:
        cv2.grabCut(np.ascontiguousarray(small), lab, None, np.zeros((1, 65)), np.zeros((1, 65)), int(iterations),
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        pass  # degenerate colour statistics: keep the seeds
    fg = np.isin(lab, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    out = np.zeros((H, W), bool)
    out[y0:y1, x0:x1] = cv2.resize(fg, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR) > 0
    return _main_component(out, (x + w / 2.0, y + h / 2.0))


def _window_mask(image: np.ndarray, llr_map: np.ndarray, box: tuple[float, float, float, float], min_area_px: int,
                 grabcut: bool) -> np.ndarray:
    """A window's positive-evidence superpixels (the connected part at its centre), re-cut by
    GrabCut when asked and large enough."""
    x, y, w, h = (int(v) for v in box)
    mask = np.zeros(llr_map.shape, bool)
    mask[y:y + h, x:x + w] = llr_map[y:y + h, x:x + w] > 0
    mask = _main_component(mask, (x + w / 2.0, y + h / 2.0))
    if grabcut and mask.sum() >= min_area_px:
        mask = _recut(image, mask)
    return mask


def _recut(image: np.ndarray, seed_mask: np.ndarray, pad_frac: float = 0.25, agree_iou: float = 0.4) -> np.ndarray:
    """GrabCut seeded by ``seed_mask`` inside its box widened by ``pad_frac`` of its side; the seed
    itself where the cut disagrees with it (IoU <= ``agree_iou``: GrabCut lost the object)."""
    x, y, w, h = mask_box(seed_mask)
    p = pad_frac * max(w, h)
    cut = grabcut_region(image, (x - p, y - p, w + 2 * p, h + 2 * p), np.where(seed_mask, 1.0, -1.0))
    return cut if mask_iou(cut, seed_mask) > agree_iou else seed_mask


def _main_component(mask: np.ndarray, centre_xy: tuple[float, float]) -> np.ndarray:
    """The connected component of ``mask`` nearest ``centre_xy`` (by area over distance), with any
    other component at least half its size (an occluder may cut an object in two)."""
    import cv2

    box = mask_box(mask)
    if box is None:
        return mask
    x0, y0, w, h = (int(v) for v in box)  # labelled inside the mask's box only: the same, faster
    n, lab, stats, cents = cv2.connectedComponentsWithStats(mask[y0:y0 + h, x0:x0 + w].astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA].astype(float)
    d = np.hypot(cents[1:, 0] + x0 - centre_xy[0], cents[1:, 1] + y0 - centre_xy[1])
    best = int(np.argmax(area / (1.0 + d / np.sqrt(area.max()))))
    keep = [1 + i for i in range(n - 1) if i == best or area[i] >= 0.5 * area[best]]
    out = np.zeros_like(mask, dtype=bool)
    out[y0:y0 + h, x0:x0 + w] = np.isin(lab, keep)
    return out


def propose_regions(
    image: np.ndarray,
    camera: Camera,
    library: Library,
    diameters_mm: Mapping[int, float],
    obj_ids: Sequence[int] | None = None,
    depth_range_mm: tuple[float, float] = (300.0, 2000.0),
    per_object: int = 2,
    per_plain_object: int | None = None,
    region_px: int | None = None,
    min_area_px: int = 150,
    merge_iou: float = 0.6,
    grabcut: bool = True,
    seed: int = 0,
    threads: int = 1,
) -> list[Proposal]:
    """Instance proposals for the library's objects in ``image`` (H, W, 3) RGB uint8.

    Per object (``obj_ids``, default every object of the library): the ``per_object``
    best windows of :func:`candidate_windows` over the superpixel colour log-likelihood ratio (for
    objects without colours, ``per_plain_object`` (default ``per_object``) windows over how badly
    the image's three dominant colours explain a superpixel), at
    the sizes ``diameters_mm`` allows in ``camera`` for depths ``depth_range_mm``. A window's mask
    is its superpixels of positive ratio (the connected part at its centre), then, with
    ``grabcut``, cut again by GrabCut seeded with that mask in its box widened by a quarter; the cut
    is kept where it agrees with the seed (IoU > 0.4). (Measured, best of 3 windows per object: mask
    IoU with the true visible mask > 0.85 for 61% of objects on synthetic scenes and 11% on LM-O
    with the re-cut, 36% / 1% with the superpixel mask alone; GrabCut seeded by the window's
    colour evidence alone: 61% / 10%, but with many empty cuts on LM-O, mean IoU 0.17 against
    0.41.) Objects without colours share one evidence map, so a proposal of theirs has every one
    of them whose size range holds it as a candidate; their touching neighbours make one blob in
    that map, so its regions of one colour (:func:`colour_regions`) are proposals too, and a window
    holding two or more of them is dropped (measured on 30 synthetic images of the plain-coloured
    YCB meshes: a proposal among the 4 best of an image covers 47% of the objects instead of 31%;
    full-tier identification 0.07 -> 0.19 with two candidates per proposal). Proposals of
    different objects covering the same pixels (mask IoU >= ``merge_iou``) are merged into one
    with all of them as candidates. Returns proposals best first; every candidate list is sorted
    by the mean log-likelihood ratio inside the mask. ``threads`` > 1 cuts the windows in that many
    threads (the same proposals).
    """
    camera.check_image(image, "image")
    ids = [int(o) for o in (obj_ids if obj_ids is not None else library.object_ids)]
    missing = [o for o in ids if o not in diameters_mm]
    if missing:
        raise FineposeError(f"no diameter for object ids {missing}")
    per_plain = per_object if per_plain_object is None else per_plain_object
    colored = [o for o in ids if o in library.colors]
    plain = [o for o in ids if o not in library.colors]
    H, W = image.shape[:2]
    sp = slic_superpixels(image, region_px or max(8, int(round(min(H, W) / 30))))
    bg = image_background_gmm(sp, seed=seed)
    # One evidence map per object with colours, one shared by all objects without.
    maps = dict(zip(colored, object_unaries(sp, library, colored, bg)))
    if plain:
        # Objects without colours (CAD models): whatever the scene's few dominant colours explain
        # badly stands out (measured on synthetic scenes of plain-coloured objects: superpixel AUC
        # object vs rest 0.96 with a 3-component GMM of the image).
        nll = -gmm_log_likelihood(image_background_gmm(sp, n_components=3, seed=seed), sp.lab_mean)
        spread = np.median(np.abs(nll - np.median(nll))) + 1e-6
        generic = np.clip((nll - np.median(nll)) / spread - 2.0, -LLR_CLIP, LLR_CLIP)
        maps.update({o: generic for o in plain})
    sides = {o: object_sides_px(camera, float(diameters_mm[o]), depth_range_mm, n_scales=7) for o in ids}

    def plain_fitting(box) -> list[int]:
        # The shared map tells the plain objects apart by size alone: each whose projected size
        # range (down to a third of it: occlusion) holds the region is a candidate.
        side = max(box[2], box[3])
        return [o for o in plain if min(sides[o]) / 3.0 <= side <= 1.15 * max(sides[o])]

    raw: list[Proposal] = []
    regions: list[np.ndarray] = []
    if plain:
        # Plain-coloured objects that touch make one blob in the shared map: its regions of one
        # colour (see colour_regions) are proposals of their own, scored like a window (evidence
        # inside over the side).
        q_sp = np.tanh(generic / 2.0)
        found = colour_regions(sp, generic, min_area_px=min_area_px)
        region_scores = [float((q_sp[idx] * sp.area_px[idx]).sum() / np.sqrt(sp.area_px[idx].sum())) for idx in found]
        for k in np.argsort(region_scores)[::-1][: per_plain * len(plain)]:
            idx = found[k]
            member = np.zeros(len(sp), bool)
            member[idx] = True
            mask = member[sp.labels]
            box = mask_box(mask)
            objs = plain_fitting(box)
            if objs:
                regions.append(idx)
                raw.append(Proposal(mask, box, region_scores[k], [(o, float(generic[idx].mean())) for o in objs]))

    def spans_regions(mask: np.ndarray) -> int:
        # How many colour regions a window's mask mostly holds, each a fair share of it.
        inside = np.bincount(sp.labels[mask], minlength=len(sp))
        return sum(inside[idx].sum() >= 0.5 * sp.area_px[idx].sum() and inside[idx].sum() >= 0.15 * mask.sum()
                   for idx in regions)

    painted: dict[int, np.ndarray] = {}
    windows: list[tuple[int, tuple, float]] = []  # (object, window, score)
    for o in colored + plain:
        key = id(maps[o])
        if key not in painted:
            painted[key] = sp.paint(maps[o])
        windows += [(o, box, score) for box, score in candidate_windows(painted[key], sides[o], top_n=per_plain if o in plain else per_object)]
    # (evidence map, window) -> mask: objects sharing a map share windows. The cuts are
    # independent and GrabCut releases the GIL (and its RNG is per thread): threads share them.
    todo = list(dict.fromkeys((id(maps[o]), box) for o, box, _ in windows))

    def cut_window(kb: tuple) -> np.ndarray:
        return _window_mask(image, painted[kb[0]], kb[1], min_area_px, grabcut)

    if threads > 1 and len(todo) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            cut = dict(zip(todo, ex.map(cut_window, todo)))
    else:
        cut = {kb: cut_window(kb) for kb in todo}
    blob: dict[tuple, bool] = {}
    for o, box, score in windows:
        key = id(maps[o])
        llr_map = painted[key]
        mask = cut[key, box]
        if mask.sum() < min_area_px:
            continue
        if o in plain:
            # A window over several touching plain objects: their colour regions stand for it.
            if (key, box) not in blob:
                blob[key, box] = spans_regions(mask) >= 2
            if blob[key, box]:
                continue
        mbox = mask_box(mask)
        objs = [o] + [q for q in plain_fitting(mbox) if q != o] if o in plain else [o]
        raw.append(Proposal(mask, mbox, score, [(q, float(llr_map[mask].mean())) for q in objs]))
    raw.sort(key=lambda p: -p.score)
    merged: list[Proposal] = []
    for p in raw:
        for q in merged:
            if box_iou(p.box, q.box) > 0 and mask_iou(p.mask, q.mask) >= merge_iou:
                q.candidates += [c for c in p.candidates if c[0] not in q.obj_ids]
                break
        else:
            merged.append(p)
    labels = sp.labels
    for q in merged:
        # Re-rank the candidates on the final mask's pixels.
        inside = np.bincount(labels[q.mask], minlength=len(sp)).astype(float)
        inside /= inside.sum()
        q.candidates = sorted(((o, float(maps[o] @ inside)) for o in q.obj_ids), key=lambda c: -c[1])
    return merged
