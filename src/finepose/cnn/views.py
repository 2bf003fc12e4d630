"""A learned view score for the coarse pose (``finepose train-views``): a small CNN that scores a
region's masked colour crop, turned by one roll, against every exemplar of a library, so that the
coarse hypotheses (:func:`~finepose.coarse.identify.coarse_hypotheses`, ``view_scores``) rank views
and objects by what the network learned from annotated scenes as well as by the exemplars' HOG,
outline and colour layout.

The network sees the crop that the coarse stage turns per roll (``library.crop_px`` square, cut
out by the region's mask) and gives log-probabilities over the library's exemplars plus one class
"no exemplar at this roll". It is trained on annotated BOP scenes with visible masks (e.g. from
``finepose synth``): each object's crop turned by a roll at which some exemplar shows it (and now
and then by any roll), the target spread over the exemplars whose pose at that roll is within
``cut_deg`` of the truth (weights exp(-d^2 / 2 sigma^2); symmetric objects: the nearest of their
symmetric poses), with the proposals' faults drawn in: jittered boxes, eroded, dilated and clipped
masks, changed light. One network belongs to one library (the file records which).
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from finepose.errors import FineposeError

if TYPE_CHECKING:
    from finepose.coarse.library import Library
    from finepose.geometry.camera import Camera

FORMAT = "finepose-views"
VERSION = 1
STORE_FACTOR = 1.5  # training crops keep this many times the object's box side, room for jitter


def library_key(library: "Library") -> dict:
    """What ties a view network to its library: exemplar count, views, objects and a digest of the
    exemplars' objects and viewpoints."""
    h = hashlib.sha1()
    for a in (library.obj_ids, library.azimuth_deg, library.elevation_deg):
        h.update(np.ascontiguousarray(np.asarray(a, np.float64)).tobytes())
    return {"exemplars": len(library), "views": library.views, "crop_px": int(library.crop_px),
            "obj_ids": [int(o) for o in library.object_ids], "digest": h.hexdigest()}


def view_net(n_exemplars: int, crop_px: int = 64):
    """The network: four conv stages (32, 64, 128 x 2, 256 channels, batch norm, max-pooling) and
    two fully connected layers, ``n_exemplars`` + 1 outputs for a (N, 4, crop_px, crop_px) input
    (:func:`view_input`)."""
    import torch.nn as nn

    if crop_px % 16:
        raise FineposeError(f"the view network needs a library crop side divisible by 16, got {crop_px}")

    def stage(i: int, o: int) -> list:
        return [nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True)]

    side = crop_px // 16
    return nn.Sequential(*stage(4, 32), nn.MaxPool2d(2), *stage(32, 64), nn.MaxPool2d(2), *stage(64, 128), *stage(128, 128),
                         nn.MaxPool2d(2), *stage(128, 256), nn.MaxPool2d(2), nn.Flatten(), nn.Linear(256 * side * side, 512),
                         nn.ReLU(inplace=True), nn.Dropout(0.2), nn.Linear(512, n_exemplars + 1))


def view_input(rgb: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """The network's input (N, 4, S, S) float32 from crops ``rgb`` (N, S, S, 3), 0..255, and their
    masks ``masks`` (N, S, S), 0..255: the colour inside the mask (0..1, less 0.5) and the mask
    (+-0.5)."""
    m = (np.asarray(masks) > 127).astype(np.float32)[..., None]
    x = np.concatenate([(np.clip(np.asarray(rgb, np.float32), 0, 255) / 255.0 - 0.5) * m, m - 0.5], axis=-1)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def _stored_box(box: Sequence[float]) -> tuple[float, float, float, float]:
    """The square a training crop keeps around an object's visible box (x, y, w, h)."""
    x, y, w, h = (float(v) for v in box)
    s = max(w, h) * STORE_FACTOR
    return (x + w / 2 - s / 2, y + h / 2 - s / 2, s, s)


def _affine3(M: np.ndarray) -> np.ndarray:
    return np.vstack([M, [0.0, 0.0, 1.0]])


def exemplar_rotations(library: "Library", which: np.ndarray | None = None) -> np.ndarray:
    """(E, 3, 3) each exemplar's rotation at roll 0 seen on the optical axis (only those of
    indices ``which``, if given)."""
    from finepose.geometry.viewpoint import viewpoint_rotation

    idx = np.arange(len(library)) if which is None else np.asarray(which)
    return np.stack([viewpoint_rotation(float(library.azimuth_deg[i]), float(library.elevation_deg[i]), 0.0) for i in idx])


@dataclass
class ViewCrops:
    """Annotated objects for training: ``rgb`` (N, S, S, 3) uint8 and ``masks`` (N, S, S) uint8
    squares of ``STORE_FACTOR`` x each object's visible box side around its centre, ``obj_ids``
    (N,), ``rotations`` (N, 3, 3) the model-to-camera rotation relative to the ray through the
    object's origin (as if it sat on the optical axis) and ``boxes`` (N, 4) the visible boxes
    (x, y, w, h, px)."""

    rgb: np.ndarray
    masks: np.ndarray
    obj_ids: np.ndarray
    rotations: np.ndarray
    boxes: np.ndarray

    def __len__(self) -> int:
        return len(self.obj_ids)

    @staticmethod
    def concat(parts: Sequence["ViewCrops"]) -> "ViewCrops":
        return ViewCrops(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("rgb", "masks", "obj_ids", "rotations", "boxes")))


def view_training_crops(root: str | Path, obj_ids: Sequence[int], split: str | None = None, min_visib_fract: float = 0.1,
                        store_px: int = 96, on_image: Callable[[], None] | None = None,
                        proposer: Callable[[np.ndarray, "Camera"], list] | None = None, proposal_iou: float = 0.5) -> ViewCrops:
    """The annotated objects of ``obj_ids`` in a BOP dataset folder ``root`` (visible masks needed,
    split ``train`` when there is one), at least ``min_visib_fract`` visible.

    With a ``proposer`` (image (H, W, 3) RGB uint8, camera -> proposals, e.g. the pipeline's
    :func:`~finepose.pipeline.classical_proposals`) each object that a proposal covers (mask IoU
    >= ``proposal_iou`` with its visible mask) gets a second crop with the mask and box of the
    proposal that covers it best: the faults the coarse stage meets, as they are."""
    from finepose.cnn.datasets import BopSegDataset
    from finepose.coarse.library import square_crop
    from finepose.geometry.viewpoint import ray_rotation
    from finepose.propose.proposal import covering_proposal, mask_box

    ds = BopSegDataset(root, split, require_masks=True)
    rgb, masks, objs, rots, boxes = [], [], [], [], []
    wanted = set(int(o) for o in obj_ids)

    def add(image: np.ndarray, m: np.ndarray, box: tuple, obj_id: int, R: np.ndarray) -> None:
        around = _stored_box(box)
        rgb.append(square_crop(image, around, store_px, pad_frac=0.0))
        masks.append(square_crop(m.astype(np.uint8) * 255, around, store_px, pad_frac=0.0))
        objs.append(obj_id)
        rots.append(R)
        boxes.append(tuple(float(v) for v in box))

    for im in ds.images:
        image = im.read_rgb()
        props = proposer(image, im.camera) if proposer is not None else []
        for g in im.gt:
            if g.obj_id not in wanted or g.visib_fract < min_visib_fract:
                continue
            m = im.read_mask(g.gt_id)
            if m is None:
                raise FineposeError(f"{im.mask_path(g.gt_id)}: missing instance mask")
            if m.sum() < 30:
                continue
            R = ray_rotation(g.pose.t).T @ g.pose.R
            add(image, m, mask_box(m), g.obj_id, R)
            p = covering_proposal(props, m, proposal_iou)
            if p is not None:
                add(image, p.mask, p.box, g.obj_id, R)
        if on_image is not None:
            on_image()
    if not objs:
        raise FineposeError(f"{root}: no annotated instance of the library's objects to train on")
    return ViewCrops(np.stack(rgb), np.stack(masks), np.array(objs), np.stack(rots), np.array(boxes))


@dataclass
class ViewTrainConfig:
    """Settings of :func:`train_view_net`.

    Attributes:
        iterations: AdamW steps (lr cosine-annealed from ``lr`` to 0).
        batch_size: crops per step.
        sigma_deg, cut_deg: the target's spread over exemplars (see the module's docstring).
        wrong_roll_share: share of crops turned by any roll (teaches "no exemplar at this roll").
        roll_jitter_deg: crops are turned this much either side of a roll that shows an exemplar
            (the coarse stage tries rolls 10 deg apart).
        seed: the draws of crops, rolls and augmentation, and the network's initial weights.
    """

    iterations: int = 5000
    batch_size: int = 64
    lr: float = 0.001
    weight_decay: float = 0.0001
    sigma_deg: float = 8.0
    cut_deg: float = 20.0
    wrong_roll_share: float = 0.15
    roll_jitter_deg: float = 8.0
    seed: int = 0
    threads: int = 2


class ViewSampler:
    """Training crops and their targets for one library (see the module's docstring)."""

    def __init__(self, library: "Library", crops: ViewCrops, symmetries: dict[int, np.ndarray], config: ViewTrainConfig):
        self.crops, self.cfg = crops, config
        self.rng = np.random.default_rng(config.seed)
        self.E, self.n = len(library), int(library.crop_px)
        self.R0 = exemplar_rotations(library)
        self.by_obj = {int(o): np.nonzero(library.obj_ids == o)[0] for o in np.unique(library.obj_ids)}
        self.syms = {o: symmetries.get(o, np.eye(3)[None]) for o in self.by_obj}
        self.good_rolls = [self._good_rolls(i) for i in range(len(crops))]

    def _good_rolls(self, i: int, within_deg: float = 15.0) -> np.ndarray:
        """The rolls (deg) at which some exemplar shows crop ``i``'s object within ``within_deg``."""
        o = int(self.crops.obj_ids[i])
        R0 = self.R0[self.by_obj[o]]
        # (symmetries, exemplars, 3, 3): ~ Rz(roll) where an exemplar fits
        M = (self.crops.rotations[i] @ self.syms[o])[:, None] @ R0.transpose(0, 2, 1)[None]
        a = np.arctan2(M[..., 1, 0], M[..., 0, 0])
        tr = np.cos(a) * (M[..., 0, 0] + M[..., 1, 1]) + np.sin(a) * (M[..., 1, 0] - M[..., 0, 1]) + M[..., 2, 2]
        d = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))
        out = np.degrees(a[d < within_deg])  # symmetry by symmetry, each in exemplar order
        return out if len(out) else np.array([0.0])

    def target(self, i: int, roll_deg: float) -> np.ndarray:
        """(E + 1,) the target of crop ``i`` turned by ``roll_deg``."""
        o = int(self.crops.obj_ids[i])
        ex = self.by_obj[o]
        w = view_weights(self.R0[ex], self.crops.rotations[i], self.syms[o], roll_deg, self.cfg.sigma_deg, self.cfg.cut_deg)
        t = np.zeros(self.E + 1, np.float32)
        if w.any():
            t[ex] = w
        else:
            t[self.E] = 1.0
        return t

    def crop(self, i: int, roll_deg: float, jitter: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Crop ``i`` as the coarse stage cuts a region's box (``square_crop``'s framing) turned
        by ``roll_deg``: (S, S, 3) float32 RGB and (S, S) uint8 mask, with the augmentation."""
        import cv2

        from finepose.coarse.library import square_crop_matrix

        rng, n = self.rng, self.n
        x, y, w, h = (float(v) for v in self.crops.boxes[i])
        stored = _affine3(square_crop_matrix(_stored_box((x, y, w, h)), self.crops.rgb.shape[1], pad_frac=0.0))
        if jitter:  # a proposal's box is not the visible one
            x += rng.normal(0, 0.05) * w
            y += rng.normal(0, 0.05) * h
            w *= math.exp(rng.normal(0, 0.08))
            h *= math.exp(rng.normal(0, 0.08))
        # stored crop -> image -> the coarse stage's crop of the (jittered) box -> turned by the roll
        turn = _affine3(cv2.getRotationMatrix2D((n / 2.0, n / 2.0), float(roll_deg), 1.0))
        M = (turn @ _affine3(square_crop_matrix((x, y, w, h), n)) @ np.linalg.inv(stored))[:2]
        img = cv2.warpAffine(self.crops.rgb[i], M, (n, n), flags=cv2.INTER_LINEAR).astype(np.float32)
        m = cv2.warpAffine(self.crops.masks[i], M, (n, n), flags=cv2.INTER_LINEAR)
        if jitter:
            img = img * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3)
            u = rng.uniform()
            if u < 0.5:
                op = cv2.erode if u < 0.25 else cv2.dilate
                m = op(m, np.ones((3, 3), np.uint8), iterations=int(rng.integers(1, 3)))
            if rng.uniform() < 0.3:  # a part the proposal misses
                cx, cy = rng.integers(0, n, 2)
                r = int(rng.integers(6, 20))
                m = m.copy()
                m[max(cy - r, 0):cy + r, max(cx - r, 0):cx + r] = 0
        return img, m

    def batch(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(inputs (size, 4, S, S), targets (size, E + 1))."""
        rng = self.rng
        imgs, masks, targets = [], [], []
        for i in rng.integers(0, len(self.crops), size):
            if rng.uniform() < self.cfg.wrong_roll_share:
                roll = float(rng.uniform(0, 360))
            else:
                roll = float(rng.choice(self.good_rolls[i]) + rng.uniform(-self.cfg.roll_jitter_deg, self.cfg.roll_jitter_deg))
            img, m = self.crop(int(i), roll)
            imgs.append(img)
            masks.append(m)
            targets.append(self.target(int(i), roll))
        return view_input(np.stack(imgs), np.stack(masks)), np.stack(targets)


def view_weights(R0: np.ndarray, R_rel: np.ndarray, symmetries: np.ndarray, roll_deg: float,
                 sigma_deg: float = 8.0, cut_deg: float = 20.0) -> np.ndarray:
    """(n,) how much each of one object's exemplars (rotations ``R0`` (n, 3, 3) at roll 0) shows the
    pose ``R_rel`` (3, 3; relative to its ray, see :class:`ViewCrops`) when the crop is turned by
    ``roll_deg``: exp(-d^2 / 2 sigma^2) for the exemplars within ``cut_deg`` of the nearest of its
    ``symmetries`` (S, 3, 3), normalised to sum 1; all zero where none is that close. The
    network's training target, and what :func:`pose_view_log_prob` weighs its output by."""
    Rh = Rotation.from_euler("z", roll_deg, degrees=True).as_matrix() @ R0
    T = (R_rel @ symmetries).reshape(-1, 9)  # every symmetric pose
    tr = (T @ Rh.reshape(-1, 9).T).max(axis=0)  # trace(Rh^T T), the nearest symmetric pose
    d = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))
    w = np.where(d < cut_deg, np.exp(-0.5 * (d / sigma_deg) ** 2), 0.0)
    total = w.sum()
    return (w / total if total > 0 else w).astype(np.float32)


def pose_view_log_prob(log_probs: np.ndarray, rolls_deg: Sequence[float], library: "Library", obj_id: int,
                       R_rel: np.ndarray, symmetries: np.ndarray, sigma_deg: float = 8.0, cut_deg: float = 20.0) -> float:
    """How likely a view network finds a region to show object ``obj_id`` in pose ``R_rel`` (3, 3;
    relative to the ray through the object, see :class:`ViewCrops`): from its (R, E)
    log-probabilities ``log_probs`` of the region's crop turned by each of ``rolls_deg``, the best
    over the rolls of log(sum of the exemplars' probabilities weighed by :func:`view_weights`).
    -inf where no exemplar at any roll is within ``cut_deg``. (Synthetic LM-O test set, true
    visible masks, 301 estimates of the right object: under -4 for 1 of the 235 within 6 deg of the
    truth, for 21 of the 47 more than 20 deg off; the truth scores higher than the estimate in 28
    of those 47.)"""
    ex = np.nonzero(library.obj_ids == obj_id)[0]
    R0 = exemplar_rotations(library, ex)
    best = -np.inf
    for r, lp in zip(rolls_deg, log_probs):
        w = view_weights(R0, R_rel, symmetries, float(r), sigma_deg, cut_deg)
        if w.any():
            best = max(best, float(np.log(np.dot(w, np.exp(lp[ex])) + 1e-12)))
    return best


def model_symmetries(models: dict) -> dict[int, np.ndarray]:
    """obj_id -> (S, 3, 3) the rotations of each model's symmetries (identity included)."""
    from finepose.models.symmetry import symmetry_transforms

    return {int(o): symmetry_transforms(m.symmetries_discrete, m.symmetries_continuous)[0] for o, m in models.items()}


def train_view_net(library: "Library", crops: ViewCrops, symmetries: dict[int, np.ndarray], out: str | Path,
                   config: ViewTrainConfig = ViewTrainConfig(),
                   on_step: Callable[[int, float], None] | None = None) -> tuple[dict, list[float]]:
    """Train a view network for ``library`` on ``crops`` and write it to ``out`` (atomically);
    returns the training summary and the loss of every step (both also in the file).
    ``on_step(iteration, loss)`` after each step.

    Call it before the process's first render (or import ``torch._dynamo`` before it): torch's
    optimizers load triton, which crashes a process where Mesa's EGL driver has loaded its LLVM."""
    import torch
    import torch.nn.functional as F

    from finepose.data.io import atomic_path

    missing = sorted(set(int(o) for o in np.unique(crops.obj_ids)) - set(int(o) for o in library.object_ids))
    if missing:
        raise FineposeError(f"training objects {missing} are not in the library")
    torch.manual_seed(config.seed)
    torch.set_num_threads(max(1, config.threads))
    sampler = ViewSampler(library, crops, symmetries, config)
    net = view_net(len(library), int(library.crop_px))
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    losses: list[float] = []
    t0 = time.perf_counter()
    net.train()
    for it in range(config.iterations):
        for g in opt.param_groups:
            g["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * it / config.iterations))
        x, t = sampler.batch(config.batch_size)
        logp = F.log_softmax(net(torch.from_numpy(x)), 1)
        loss = -(torch.from_numpy(t) * logp).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.item()))
        if on_step is not None:
            on_step(it + 1, losses[-1])
    summary = {"iterations": config.iterations, "instances": len(crops), "train_s": round(time.perf_counter() - t0, 1),
               "final_loss_mean_100": float(np.mean(losses[-100:])), "config": asdict(config)}
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    data = {"format": FORMAT, "version": VERSION, "library": library_key(library), "state_dict": state,
            "summary": summary, "losses": losses}
    with atomic_path(out) as tmp:
        torch.save(data, tmp)
    return summary, losses


@dataclass
class ViewScorer:
    """A trained view network for ``library``, as the coarse stage's ``view_scores``: called with
    turned crops ``rgb`` (N, S, S, 3) and ``masks`` (N, S, S) it gives (N, E) log-probabilities of
    the library's exemplars."""

    path: Path
    library_digest: str
    net: object = field(repr=False)
    summary: dict = field(default_factory=dict)
    _recent: dict = field(default_factory=dict, repr=False)

    def __call__(self, rgb: np.ndarray, masks: np.ndarray) -> np.ndarray:
        import torch

        # The pipeline asks twice for a region's crops (its coarse hypotheses, then its refined
        # estimates' view scores): the same crops are scored once.
        key = hashlib.sha1(np.ascontiguousarray(rgb).tobytes() + np.ascontiguousarray(masks).tobytes()).hexdigest()
        if key in self._recent:
            return self._recent[key].copy()
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # called from each of the pipeline's processes, one core each
        try:
            with torch.no_grad():
                z = self.net(torch.from_numpy(view_input(rgb, masks)))
                out = torch.log_softmax(z, 1)[:, :-1].numpy()
        finally:
            torch.set_num_threads(threads)
        if len(self._recent) >= 8:
            self._recent.pop(next(iter(self._recent)))
        self._recent[key] = out
        return out.copy()

    @property
    def kernel(self) -> tuple[float, float]:
        """(sigma_deg, cut_deg) of the targets it was trained on (:func:`view_weights`)."""
        cfg = self.summary.get("config", {})
        return float(cfg.get("sigma_deg", ViewTrainConfig.sigma_deg)), float(cfg.get("cut_deg", ViewTrainConfig.cut_deg))


_SCORERS: dict[tuple[str, int, str], ViewScorer] = {}


def load_view_scorer(path: str | Path, library: "Library") -> ViewScorer:
    """The view network in ``path`` for ``library`` (kept loaded for the process), with a one-line
    error for a missing, corrupt or foreign file, or a network of another library."""
    import torch

    key = library_key(library)
    p = Path(path)
    if not p.is_file():
        raise FineposeError(f"{p}: no such view network file")
    cache_key = (str(p.resolve()), p.stat().st_mtime_ns, key["digest"])  # a file written again is read again
    cached = _SCORERS.get(cache_key)
    if cached is not None:
        return cached
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for bad files
        raise FineposeError(f"{p}: not a readable view network (corrupt or truncated: {type(e).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise FineposeError(f"{p}: not a finepose view network (finepose train-views makes them)")
    if data.get("version") != VERSION:
        raise FineposeError(f"{p}: view network version {data.get('version')} (this finepose reads {VERSION})")
    lk = data.get("library", {})
    if lk.get("digest") != key["digest"]:
        raise FineposeError(f"{p}: a view network of another library ({lk.get('exemplars')} exemplars, views "
                            f"{lk.get('views')!r}, objects {lk.get('obj_ids')}); train one for this library")
    net = view_net(len(library), int(library.crop_px))
    net.load_state_dict({k: v.float() for k, v in data["state_dict"].items()})
    net.eval()
    scorer = ViewScorer(p, key["digest"], net, dict(data.get("summary", {})))
    _SCORERS[cache_key] = scorer
    return scorer
