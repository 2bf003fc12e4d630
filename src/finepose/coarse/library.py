"""The exemplar library (SPEC §2, §5): views of every object rendered from a viewpoint set, their HOG
features and silhouettes, whitened-HOG LDA exemplar classifiers and per-object colour models, built
once and saved as one versioned file that loads fast.

Each exemplar is the object seen from one viewpoint (azimuth, elevation; roll 0), rendered on the
optical axis at a distance that makes its silhouette fill a ``crop_px`` square, then cropped to its
silhouette box (square, centred) and resized to ``crop_px``. Roll is not rendered: queries are
turned instead (:mod:`finepose.coarse.identify`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from finepose.errors import FineposeError
from finepose.geometry.camera import Camera
from finepose.geometry.viewpoint import Viewpoint, icosphere_viewpoints, thesis_viewpoints, viewpoint_to_pose
from finepose.models.object_model import ObjectModel
from finepose.render.renderer import Renderer

LIBRARY_FORMAT = "finepose-library"
_LIBRARY_ARRAYS = ("obj_ids", "azimuth_deg", "elevation_deg", "hog", "hog_sil", "silhouettes", "colour_layouts", "lda_w", "lda_b",
                   "side_distance", "center_offset", "hog_mean")  # every library file's arrays
LIBRARY_VERSION = 3
SIL_PX = 32  # side of the stored exemplar silhouettes (binary, for silhouette IoU)
LAYOUT_CELLS = 16  # cells per side of the stored exemplar colour layouts (Lab, for the coarse score)
HOG_CELL = 8
HOG_BLOCK = 2
HOG_BINS = 9


def _cell_histograms(g: np.ndarray, cr: int, cc: int) -> np.ndarray:
    """Per-cell orientation histograms (n, cr, cc, HOG_BINS) of a stack of grey crops ``g``
    (n, H, W) float64: central differences (0 on the border rows / columns), the magnitude added
    whole to its unsigned orientation's bin (a leftward gradient is bin 0, as scikit-image has
    it), summed in raster order (as ``np.bincount`` would)."""
    n, H, W = g.shape
    hist = np.zeros((n, cr, cc, HOG_BINS))
    # Bin b of the unsigned orientation holds angles in [b, b + 1) x 180 / HOG_BINS deg; an angle
    # is at or past a bin's start where its cosine is at or below the start's (no arctan needed).
    edges = np.cos(np.arange(1, HOG_BINS) * (np.pi / HOG_BINS))
    for k in range(n):
        for r in range(cr * HOG_CELL):
            for c in range(cc * HOG_CELL):
                gr = g[k, r + 1, c] - g[k, r - 1, c] if 0 < r < H - 1 else 0.0
                gc = g[k, r, c + 1] - g[k, r, c - 1] if 0 < c < W - 1 else 0.0
                if gr < 0 or (gr == 0 and gc < 0):  # the opposite direction: the same orientation
                    gr, gc = -gr, -gc
                mag = np.sqrt(gr * gr + gc * gc)
                b = 0
                for e in edges:
                    if gc <= mag * e:
                        b += 1
                hist[k, r // HOG_CELL, c // HOG_CELL, b] += mag
    return hist


_CELL_HISTOGRAMS = None  # compiled on the first call (numba is imported only then)


def hog_features(gray: np.ndarray) -> np.ndarray:
    """HOG of a grey crop (H, W) or of a stack of them (N, H, W): 8x8 cells, 2x2 blocks, 9
    unsigned orientation bins, L2-Hys, as float32 (D,) or (N, D).

    The same features as ``skimage.feature.hog(gray, 9, (8, 8), (2, 2), "L2-Hys")`` (central
    differences, hard binning of the magnitude by orientation mod 180 deg, whole cells only),
    computed for a whole stack at once by one compiled loop: the coarse search describes every
    roll of 13 boxes per region (117 crops), which took scikit-image's per-block Python loop 0.8
    ms a crop and NumPy's whole-stack arithmetic ~1 ms (here ~0.1 ms)."""
    global _CELL_HISTOGRAMS
    if _CELL_HISTOGRAMS is None:
        from finepose.jit import compiled

        _CELL_HISTOGRAMS = compiled(_cell_histograms)
    g = np.asarray(gray, dtype=np.float64)
    single = g.ndim == 2
    if single:
        g = g[None]
    n, H, W = g.shape
    cr, cc = H // HOG_CELL, W // HOG_CELL
    hist = _CELL_HISTOGRAMS(np.ascontiguousarray(g), cr, cc) / (HOG_CELL * HOG_CELL)
    br, bc = cr - HOG_BLOCK + 1, cc - HOG_BLOCK + 1
    blocks = np.stack([hist[:, i:i + br, j:j + bc] for i in range(HOG_BLOCK) for j in range(HOG_BLOCK)], axis=3)
    blocks = blocks.reshape(n, br, bc, HOG_BLOCK * HOG_BLOCK * HOG_BINS)
    eps2 = 1e-10  # scikit-image's eps = 1e-5, squared
    blocks = np.minimum(blocks / np.sqrt((blocks ** 2).sum(axis=-1, keepdims=True) + eps2), 0.2)
    blocks = blocks / np.sqrt((blocks ** 2).sum(axis=-1, keepdims=True) + eps2)
    out = blocks.reshape(n, -1).astype(np.float32)
    return out[0] if single else out


def square_crop_matrix(box: tuple[float, float, float, float], size: int, pad_frac: float = 0.08) -> np.ndarray:
    """(2, 3) the affine map from image pixels to :func:`square_crop`'s crop of ``box``."""
    x, y, w, h = box
    side = max(w, h) * (1 + 2 * pad_frac) + 2
    cx, cy = x + w / 2.0, y + h / 2.0
    s = size / side
    return np.array([[s, 0, size / 2.0 - s * cx], [0, s, size / 2.0 - s * cy]], dtype=np.float64)


def square_crop(image: np.ndarray, box: tuple[float, float, float, float], size: int, pad_frac: float = 0.08) -> np.ndarray:
    """The square around ``box`` (x, y, w, h), padded by ``pad_frac`` of its side, resized to ``size``
    (pixels outside the image are black)."""
    import cv2

    M = square_crop_matrix(box, size, pad_frac)
    return cv2.warpAffine(image, M, (size, size), flags=cv2.INTER_AREA if M[0, 0] < 1 else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass
class Library:
    """Exemplars of a set of objects, their classifiers and colour models.

    Arrays are stacked over all exemplars (E of them): ``obj_ids`` (E,), ``azimuth_deg``,
    ``elevation_deg`` (E,), ``hog`` (E, D) appearance HOG, ``hog_sil`` (E, D) silhouette HOG,
    ``silhouettes`` (E, SIL_PX * SIL_PX) uint8 0/1 silhouette in the same square crop,
    ``colour_layouts`` (E, LAYOUT_CELLS * LAYOUT_CELLS, 4) float32 (float16 values; float16 in the
    file) the colour layout in the HOG's square crop
    (:func:`cells_to_lab`: the object's mean Lab colour per cell and the share of the cell it covers),
    ``lda_w`` (E, D) whitened-HOG LDA weights and ``lda_b`` (E,) biases, ``side_distance`` (E,) the
    silhouette's larger side (px) times the render distance (mm), at focal ``focal_px``: a
    box of side ``s`` px seen with focal ``f`` puts the object at ``side_distance * f / focal_px / s`` mm, ``center_offset`` (E, 2) the projected model origin relative to the silhouette box centre
    in units of that side. ``colors`` maps obj_id to a colour GMM (weights, means, covariances in
    Lab) of the object, ``background`` is a background colour GMM. Articulated objects'
    exemplars are rendered at a few configurations (:meth:`ArticulatedModel.grid_q`):
    ``joint_values`` (E, J) holds each exemplar's joint values (rad / mm) in the order of
    ``joint_names[obj_id]``, NaN past an object's joints and for rigid objects (None when the
    library has no articulated object).
    """

    obj_ids: np.ndarray
    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    hog: np.ndarray
    hog_sil: np.ndarray
    silhouettes: np.ndarray
    colour_layouts: np.ndarray
    lda_w: np.ndarray
    lda_b: np.ndarray
    side_distance: np.ndarray
    center_offset: np.ndarray
    crop_px: int
    focal_px: float
    views: str
    models_source: str
    models_scale: float = 1.0
    names: dict[int, str] = field(default_factory=dict)
    colors: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    background: dict[str, np.ndarray] = field(default_factory=dict)
    hog_mean: np.ndarray | None = None
    joint_values: np.ndarray | None = None
    joint_names: dict[int, list[str]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.obj_ids)

    def load_models(self, models: str | Path | None = None) -> dict[int, ObjectModel]:
        """The library's object models: from ``models`` (a models path) or from where the library
        was built from (``models_source``, at ``models_scale``); only the library's objects."""
        from finepose.models import load_models

        src = Path(models) if models is not None else Path(self.models_source)
        if models is None and not src.exists():
            raise FineposeError(f"the library was built from {self.models_source}, which is not here: pass --models")
        ms = load_models(src, scale=self.models_scale)
        missing = sorted(set(self.object_ids) - set(ms))
        if missing:
            raise FineposeError(f"{src}: has no models of the library's object ids {missing}")
        for o in self.object_ids:
            # The exemplars' widest view is about the model's diameter (0.7-1.25 of it for every
            # library measured); a model of another unit would find nothing, silently.
            seen_mm = float(self.side_distance[self.obj_ids == o].max()) / self.focal_px
            if not 0.4 < seen_mm / max(ms[o].diameter_mm, 1e-9) < 2.5:
                raise FineposeError(f"{src}: object {o} is {ms[o].diameter_mm:.4g} mm across at the library's scale "
                                    f"{self.models_scale:g}, but its exemplars show it {seen_mm:.4g} mm across: models in "
                                    f"another unit than the library was built from ({self.models_source})?")
        return {k: m for k, m in ms.items() if k in set(self.object_ids)}

    def exemplar_joints(self, exemplar: int) -> dict[str, float] | None:
        """The joint values (name -> rad / mm) an exemplar was rendered at; None for rigid objects."""
        names = self.joint_names.get(int(self.obj_ids[exemplar]))
        if not names or self.joint_values is None:
            return None
        return {n: float(v) for n, v in zip(names, self.joint_values[exemplar])}

    @property
    def object_ids(self) -> list[int]:
        return sorted(int(i) for i in np.unique(self.obj_ids))

    # ---------------------------------------------------------------- file
    def save(self, path: str | Path) -> Path:
        """One ``.npz`` file (compressed) with a JSON header; written atomically."""
        from finepose.data.io import atomic_path

        path = Path(path)
        meta = {
            "format": LIBRARY_FORMAT, "version": LIBRARY_VERSION, "crop_px": self.crop_px,
            "focal_px": self.focal_px, "views": self.views, "models_source": self.models_source,
            "models_scale": self.models_scale,
            "names": {str(k): v for k, v in self.names.items()}, "color_objects": sorted(self.colors),
            "joint_names": {str(k): v for k, v in self.joint_names.items()},
        }
        arrays = {k: getattr(self, k) for k in _LIBRARY_ARRAYS}
        arrays["colour_layouts"] = self.colour_layouts.astype(np.float16)
        if self.joint_values is not None:
            arrays["joint_values"] = self.joint_values
        for obj_id, g in self.colors.items():
            for k, v in g.items():
                arrays[f"color_{obj_id}_{k}"] = v
        for k, v in self.background.items():
            arrays[f"background_{k}"] = v
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Library":
        path = Path(path)
        if not path.is_file():
            raise FineposeError(f"{path}: no such library file (build one with: finepose library build)")
        try:
            z = np.load(path, allow_pickle=False)
            meta = json.loads(bytes(z["meta"]).decode())
        except Exception as exc:
            raise FineposeError(f"{path}: not a finepose library ({type(exc).__name__}: {exc})") from None
        if meta.get("format") != LIBRARY_FORMAT:
            raise FineposeError(f"{path}: not a finepose library")
        if meta.get("version") != LIBRARY_VERSION:
            raise FineposeError(f"{path}: library format version {meta.get('version')}, this finepose reads {LIBRARY_VERSION}: rebuild it")
        missing = [k for k in _LIBRARY_ARRAYS if k not in z]
        if missing:
            raise FineposeError(f"{path}: the library lacks {', '.join(missing)} (damaged or written by another finepose): rebuild it")
        if len(z["obj_ids"]) == 0:
            raise FineposeError(f"{path}: the library is empty")
        colors = {int(o): {k: z[f"color_{o}_{k}"] for k in ("weights", "means", "covariances")} for o in meta["color_objects"]}
        background = {k: z[f"background_{k}"] for k in ("weights", "means", "covariances") if f"background_{k}" in z}
        return cls(
            obj_ids=z["obj_ids"], azimuth_deg=z["azimuth_deg"], elevation_deg=z["elevation_deg"], hog=z["hog"], hog_sil=z["hog_sil"], silhouettes=z["silhouettes"],
            colour_layouts=z["colour_layouts"].astype(np.float32),  # once here, not per query
            lda_w=z["lda_w"], lda_b=z["lda_b"], side_distance=z["side_distance"], center_offset=z["center_offset"], crop_px=int(meta["crop_px"]),
            focal_px=float(meta["focal_px"]), views=meta["views"],
            models_source=meta["models_source"], models_scale=float(meta.get("models_scale", 1.0)), names={int(k): v for k, v in meta["names"].items()}, colors=colors,
            background=background, hog_mean=z["hog_mean"],
            joint_values=z["joint_values"] if "joint_values" in z else None,
            joint_names={int(k): list(v) for k, v in meta.get("joint_names", {}).items()},
        )


VIEW_SETS = ("thesis", "ico1", "ico2", "ico3", "thesis-full", "ico1-full", "ico2-full", "ico3-full")


def viewpoint_set(name: str, distance_mm: float) -> list[Viewpoint]:
    """``thesis`` (181 views), ``ico1`` (26), ``ico2`` (89) or ``ico3`` (337): upper-hemisphere sets
    (objects standing upright, the model's z up); with ``-full`` (326, 42, 162, 642 views) the whole
    sphere, for objects that may lie on any side."""
    if name not in VIEW_SETS:
        raise FineposeError(f"--views must be one of {', '.join(VIEW_SETS)}, got {name!r}")
    base, _, full = name.partition("-")
    hemi = "full" if full else "upper"
    if base == "thesis":
        return thesis_viewpoints(distance_mm, hemi)
    return icosphere_viewpoints(int(base[3]), hemi, distance_mm)


def full_sphere(views: str) -> bool:
    """Whether a view set covers the whole sphere (then every roll is possible too)."""
    return views.endswith("-full")


def fit_gmm(samples: np.ndarray, k: int, seed: int, reg_covar: float = 1.0, samples_per_component: int = 20,
            max_iter: int = 100, tol: float = 1e-3) -> dict[str, np.ndarray]:
    """A full-covariance GMM of ``samples`` (N, D) as a dict (``weights``, ``means``,
    ``covariances``), with at most one component per ``samples_per_component`` samples, by EM
    from a k-means++ start; ``reg_covar`` is added to every covariance's diagonal, and EM stops
    after ``max_iter`` rounds or when the mean log-likelihood gains less than ``tol``.

    Plain NumPy: these fits are small (a few thousand colours, a handful of components) and many
    (four per object segmentation), where scikit-learn's per-call overhead was most of the time
    (measured: 29 ms per fit against about 5 ms)."""
    import warnings

    from scipy.cluster.vq import kmeans2

    X = np.asarray(samples, np.float64)
    n, d = X.shape
    k = int(min(k, max(1, n // samples_per_component)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an empty k-means cluster is dropped below
        _, labels = kmeans2(X, k, iter=10, minit="++", seed=seed)
    resp = np.zeros((n, k))
    resp[np.arange(n), labels] = 1.0
    resp = resp[:, resp.sum(0) > 0]
    eye = reg_covar * np.eye(d)
    prev = -np.inf
    for it in range(max_iter + 1):
        nk = resp.sum(0) + 1e-10
        means = (resp.T @ X) / nk[:, None]
        diff = X[None, :, :] - means[:, None, :]  # (K, N, D)
        cov = np.einsum("kn,kni,knj->kij", resp.T, diff, diff) / nk[:, None, None] + eye
        gmm = {"weights": nk / n, "means": means, "covariances": cov}
        if it == max_iter:
            break
        logp = _component_log_density(gmm, X)  # (N, K)
        norm = np.logaddexp.reduce(logp, axis=1)
        resp = np.exp(logp - norm[:, None])
        ll = float(norm.mean())
        if ll - prev < tol:
            break
        prev = ll
    return gmm


def _component_log_density(gmm: Mapping[str, np.ndarray], X: np.ndarray) -> np.ndarray:
    """log(weight_k) + log N(x | mean_k, cov_k), (N, K)."""
    X = np.asarray(X, np.float64)
    L = np.linalg.cholesky(gmm["covariances"])  # (K, D, D)
    Linv = np.linalg.inv(L)
    diff = X[None, :, :] - gmm["means"][:, None, :]  # (K, N, D)
    z = diff @ Linv.transpose(0, 2, 1)  # rows L^-1 (x - mean)
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
    maha = np.einsum("knd,knd->kn", z, z)
    return (np.log(gmm["weights"])[:, None] - 0.5 * (maha + logdet[:, None] + X.shape[1] * np.log(2 * np.pi))).T


def gmm_log_likelihood(gmm: Mapping[str, np.ndarray], X: np.ndarray) -> np.ndarray:
    """Log density (N,) of samples ``X`` (N, D) under a full-covariance GMM given as ``weights``
    (K,), ``means`` (K, D) and ``covariances`` (K, D, D)."""
    return np.logaddexp.reduce(_component_log_density(gmm, X), axis=1)


def lab_colors(rgb: np.ndarray) -> np.ndarray:
    """CIE Lab (OpenCV's 8-bit scaling) of RGB colours (..., 3) uint8, as float (N, 3)."""
    import cv2

    return cv2.cvtColor(rgb.reshape(-1, 1, 3).astype(np.uint8), cv2.COLOR_RGB2LAB).reshape(-1, 3).astype(np.float64)


def colour_cells(rgb: np.ndarray, mask: np.ndarray, size: int = LAYOUT_CELLS) -> np.ndarray:
    """Object crops ``rgb`` (N, n, n, 3) uint8 with their ``mask`` (N, n, n) uint8 (0 / 255, or any
    weights) shrunk to ``size`` x ``size`` cells: (N, size, size, 4) float32, per cell the mean over
    its pixels of the RGB (0..1) times the mask (0..1) and the share of the cell the mask covers —
    linear in the pixels, so cells can be turned or resampled before :func:`cells_to_lab`."""
    import cv2

    m = mask.astype(np.float32) / 255.0
    weighted = np.concatenate([rgb.astype(np.float32) * (m[..., None] / 255.0), m[..., None]], axis=-1)
    n = rgb.shape[1]
    if n % size == 0:  # cell means as sums of strided views (much faster than a reshaped mean)
        k = n // size
        return sum(weighted[:, i::k, j::k] for i in range(k) for j in range(k)) / (k * k)
    return np.stack([cv2.resize(c, (size, size), interpolation=cv2.INTER_AREA) for c in weighted])


def cells_to_lab(cells: np.ndarray) -> np.ndarray:
    """Colour layouts (N, size * size, 4) float32 — per cell the mean Lab colour (L 0..100, a and b
    about -128..127) of its masked pixels and the share it covers — from :func:`colour_cells`'
    (N, size, size, 4). Dividing the masked pixels' sum by the cover, not averaging the cut-out
    crop, keeps the black around the object out of the border cells."""
    import cv2

    N = len(cells)
    cover = cells[..., 3]
    mean = np.clip(cells[..., :3] / np.maximum(cover, 1e-6)[..., None], 0.0, 1.0).astype(np.float32)
    out = np.empty((N, cover[0].size, 4), np.float32)
    out[..., :3] = cv2.cvtColor(mean.reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(N, -1, 3)
    out[..., 3] = cover.reshape(N, -1)
    return out


def _background_crops(n: int, size: int, seed: int) -> list[np.ndarray]:
    """Grey crops of the photographs bundled with scikit-image: negatives for the LDA statistics."""
    import cv2

    from finepose.data.synth import _photos

    rng = np.random.default_rng(seed)
    photos = _photos()
    out = []
    for _ in range(n):
        p = photos[rng.integers(len(photos))]
        s = int(rng.integers(min(p.shape[:2]) // 4, min(p.shape[:2])))
        y, x = rng.integers(0, p.shape[0] - s + 1), rng.integers(0, p.shape[1] - s + 1)
        out.append(cv2.resize(cv2.cvtColor(p[y:y + s, x:x + s], cv2.COLOR_RGB2GRAY), (size, size), interpolation=cv2.INTER_AREA))
    return out


def build_library(
    models: Mapping[int, ObjectModel],
    renderer: Renderer,
    views: str = "thesis",
    crop_px: int = 64,
    seed: int = 0,
    on_object: Callable[[int], None] | None = None,
    models_source: str = "",
    models_scale: float = 1.0,
    joint_step_deg: float = 60.0,
) -> Library:
    """Render and describe every object's exemplar views and train the classifiers (see the module
    doc). Whitened-HOG LDA: one shared covariance over exemplars and natural-image background crops,
    ``w_i = S^-1 (x_i - mu)``, bias ``-w_i . (x_i + mu) / 2``. Articulated objects are rendered at
    every configuration of :meth:`~finepose.models.articulated.ArticulatedModel.grid_q` with
    ``joint_step_deg`` (so many times the views: the folding ruler's two joints of 300 deg make 25
    configurations at 60 deg)."""
    if not models:
        raise FineposeError("no models to build a library from")
    from finepose.data.synth import _photos
    from finepose.models.articulated import ArticulatedModel

    focal = 600.0
    rows: dict[str, list] = {k: [] for k in ("obj_ids", "az", "el", "hog", "hog_sil", "sil", "layout", "size", "offset", "joints")}
    colors: dict[int, dict[str, np.ndarray]] = {}
    names: dict[int, str] = {}
    joint_names: dict[int, list[str]] = {}
    render_px = 4 * crop_px
    cam = Camera.from_intrinsics(focal, focal, render_px / 2.0, render_px / 2.0, render_px, render_px)
    for obj_id, model in models.items():
        names[int(obj_id)] = model.name
        obj_px: list[np.ndarray] = []
        if isinstance(model, ArticulatedModel):
            joint_names[int(obj_id)] = model.joint_names
            for q in model.grid_q(joint_step_deg):
                posed = model.posed(q)
                _add_exemplars(renderer, cam, posed, int(obj_id), model.q_vector(q), views, crop_px, rows, obj_px)
                renderer.forget(posed)  # a posed mesh, used once
        else:
            _add_exemplars(renderer, cam, model, int(obj_id), np.zeros(0), views, crop_px, rows, obj_px)
        if model.has_color and obj_px:
            colors[int(obj_id)] = fit_gmm(lab_colors(np.concatenate(obj_px)), 5, seed)
        if on_object is not None:
            on_object(int(obj_id))
    if not rows["hog"]:
        raise FineposeError("no exemplar view showed any object (models too small?)")
    X = np.stack(rows["hog"]).astype(np.float64)
    neg = np.stack([hog_features(g) for g in _background_crops(400, crop_px, seed)]).astype(np.float64)
    pool = np.vstack([X, neg])
    mu = pool.mean(axis=0)
    S = np.cov((pool - mu).T) + 0.01 * np.eye(pool.shape[1])
    W = np.linalg.solve(S, (X - mu).T).T
    b = -0.5 * np.einsum("ij,ij->i", W, X + mu)
    bg = fit_gmm(lab_colors(np.concatenate([p.reshape(-1, 3)[::37] for p in _photos()])), 8, seed)
    joint_values = None
    if joint_names:
        joint_values = np.full((len(rows["joints"]), max(len(v) for v in joint_names.values())), np.nan)
        for i, v in enumerate(rows["joints"]):
            joint_values[i, : len(v)] = v
    return Library(
        obj_ids=np.array(rows["obj_ids"], np.int32), azimuth_deg=np.array(rows["az"]), elevation_deg=np.array(rows["el"]),
        hog=X.astype(np.float32), hog_sil=np.stack(rows["hog_sil"]).astype(np.float32),
        silhouettes=np.stack(rows["sil"]).astype(np.uint8), colour_layouts=np.stack(rows["layout"]).astype(np.float16).astype(np.float32), lda_w=W.astype(np.float32),
        lda_b=b.astype(np.float32), side_distance=np.array(rows["size"]), center_offset=np.array(rows["offset"]), crop_px=crop_px,
        focal_px=focal, views=views, models_source=models_source, models_scale=models_scale, names=names, colors=colors,
        background=bg, hog_mean=mu.astype(np.float32), joint_values=joint_values, joint_names=joint_names,
    )


def _add_exemplars(renderer: Renderer, cam: Camera, m: ObjectModel, obj_id: int, joints: np.ndarray, views: str,
                   crop_px: int, rows: dict[str, list], obj_px: list[np.ndarray]) -> None:
    """Render the rigid mesh ``m`` (object ``obj_id`` at joint values ``joints``, empty for a rigid
    object) from every viewpoint of ``views`` with ``cam`` and append each exemplar's features to
    ``rows`` and a sample of its rendered colours to ``obj_px``."""
    import cv2

    # Distance at which the object's diameter spans ~80% of the render.
    dist = cam.fx * m.diameter_mm / (0.8 * cam.width)
    for vp in viewpoint_set(views, dist):
        pose = viewpoint_to_pose(vp)
        res = renderer.render(cam, [(m, pose)], rgb=True, ambient=0.45)
        mask = res.mask > 0
        ys, xs = np.nonzero(mask)
        if len(xs) < 20:
            continue
        box = (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        gray = cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY)
        m8 = mask.astype(np.uint8) * 255
        m_crop = square_crop(m8, box, crop_px)  # the silhouette in the HOG's crop: its HOG and its colour layout
        rows["hog"].append(hog_features(square_crop(gray, box, crop_px)))
        rows["hog_sil"].append(hog_features(m_crop))
        rows["sil"].append((square_crop(m8, box, SIL_PX) > 127).reshape(-1))
        rows["layout"].append(cells_to_lab(colour_cells(square_crop(res.rgb, box, crop_px)[None], m_crop[None]))[0])
        side = max(box[2], box[3])
        origin = cam.project(pose.apply(np.zeros((1, 3))))[0]
        centre = np.array([box[0] + box[2] / 2.0, box[1] + box[3] / 2.0])
        rows["obj_ids"].append(obj_id)
        rows["az"].append(vp.azimuth_deg)
        rows["el"].append(vp.elevation_deg)
        # Size normalised to the library's reference distance (size x distance is constant).
        rows["size"].append(side * dist)
        rows["offset"].append((origin - centre) / side)
        rows["joints"].append(joints)
        obj_px.append(res.rgb[mask][:: max(1, mask.sum() // 400)])
