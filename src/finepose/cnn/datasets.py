"""Instance-segmentation samples for training and evaluating the CNN proposals.

Two layouts are read as they are:

- BOP folders (e.g. written by ``finepose synth``): ``<split>/<scene>/rgb``, ``scene_gt.json``,
  ``scene_gt_info.json`` and ``mask_visib/`` (visible masks). Classes are the object ids.
- PASCAL VOC 2012 (``JPEGImages``, ``SegmentationClass``, ``SegmentationObject``,
  ``ImageSets/Segmentation/<split>.txt``) and SBD (``img``, ``cls``, ``inst`` .mat files,
  ``<split>.txt``). Classes are VOC's 20 names.

A sample is an RGB image and its instances (class index 1..C, box, visible mask); augmentation
happens on the fly in :func:`augment`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from finepose.errors import FineposeError

VOC_CLASSES = (
    "aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair", "cow", "diningtable", "dog",
    "horse", "motorbike", "person", "pottedplant", "sheep", "sofa", "train", "tvmonitor",
)


@dataclass
class Sample:
    """One image with its instances.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        labels: (N,) class indices in 1..C.
        boxes: (N, 4) float ``x0, y0, x1, y1`` px (x1, y1 exclusive).
        masks: (N, H, W) bool visible masks, or None where the dataset has none (then only
            boxes can be scored).
        key: where it comes from (``scene/image`` or a VOC image name).
    """

    image: np.ndarray
    labels: np.ndarray
    boxes: np.ndarray
    masks: np.ndarray | None
    key: str


def masks_boxes(masks: np.ndarray) -> np.ndarray:
    """(N, 4) ``x0, y0, x1, y1`` boxes of (N, H, W) masks (x1, y1 exclusive; zeros when empty)."""
    out = np.zeros((len(masks), 4), np.float32)
    for k, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if len(xs):
            out[k] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return out


class BopSegDataset:
    """Instances of a BOP dataset folder, one sample per image.

    Args:
        root: dataset folder; split: split folder (``train`` when it exists, else ``test``).
        obj_ids: the classes, in order (default: every object id annotated in the split).
        min_visib_fract: instances less visible than this are left out of the targets.
        require_masks: raise when the dataset has no ``mask_visib`` masks (training needs them).
        scene_ids: only these scenes.
    """

    def __init__(self, root: str | Path, split: str | None = None, obj_ids: Sequence[int] | None = None,
                 min_visib_fract: float = 0.1, require_masks: bool = False, scene_ids: Sequence[int] | None = None):
        from finepose.data.bop import BopDataset

        root = Path(root)
        if split is None:
            split = "train" if (root / "train").is_dir() else "test"
        self.bop = BopDataset(root, split)
        self.min_visib_fract = min_visib_fract
        self.images = list(self.bop.images(scene_ids))
        if not self.images:
            raise FineposeError(f"{root}: no images in split {split!r}")
        seen = sorted({g.obj_id for im in self.images for g in im.gt})
        self.obj_ids = list(obj_ids) if obj_ids is not None else seen
        if not self.obj_ids:
            raise FineposeError(f"{root}: no annotated objects in split {split!r}")
        self.class_names = [f"obj_{o:06d}" for o in self.obj_ids]
        self._index = {o: k + 1 for k, o in enumerate(self.obj_ids)}
        first = self.images[0]
        self.has_masks = bool(first.gt) and first.mask_path(0).is_file()
        if require_masks and not self.has_masks:
            raise FineposeError(f"{root}: split {split!r} has no mask_visib/ instance masks (needed to train)")

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> Sample:
        im = self.images[i]
        rgb = im.read_rgb()
        labels, masks, boxes = [], [], []
        for g in im.gt:
            if g.obj_id not in self._index or g.visib_fract < self.min_visib_fract:
                continue
            if self.has_masks:
                m = im.read_mask(g.gt_id)
                if m is None:
                    raise FineposeError(f"{im.mask_path(g.gt_id)}: missing instance mask")
                if not m.any():
                    continue
                masks.append(m)
            else:
                b = g.bbox_visib
                if b is None or b[2] <= 0 or b[3] <= 0:
                    continue
                boxes.append((b[0], b[1], b[0] + b[2], b[1] + b[3]))
            labels.append(self._index[g.obj_id])
        h, w = rgb.shape[:2]
        m_arr = np.array(masks, bool).reshape(-1, h, w) if self.has_masks else None
        b_arr = masks_boxes(m_arr) if m_arr is not None else np.array(boxes, np.float32).reshape(-1, 4)
        return Sample(rgb, np.array(labels, np.int64), b_arr, m_arr, f"{im.scene_id}/{im.im_id}")


class VocSegDataset:
    """PASCAL VOC 2012 segmentation (``root`` holds ``JPEGImages``) or SBD (``root`` holds ``img``,
    ``cls``, ``inst``) instances; ``split`` names the image list (``train``, ``val``)."""

    def __init__(self, root: str | Path, split: str = "train"):
        self.root = Path(root)
        if (self.root / "JPEGImages").is_dir():
            self.layout = "voc"
            list_file = self.root / "ImageSets" / "Segmentation" / f"{split}.txt"
        elif (self.root / "img").is_dir() and (self.root / "inst").is_dir():
            self.layout = "sbd"
            list_file = self.root / f"{split}.txt"
        else:
            raise FineposeError(f"{self.root}: neither a VOC 2012 folder (JPEGImages/) nor SBD (img/, cls/, inst/)")
        if not list_file.is_file():
            raise FineposeError(f"{list_file}: no such image list for split {split!r}")
        self.names = [s.strip() for s in list_file.read_text().splitlines() if s.strip()]
        if not self.names:
            raise FineposeError(f"{list_file}: empty image list")
        self.class_names = list(VOC_CLASSES)
        self.obj_ids = None
        self.has_masks = True

    def __len__(self) -> int:
        return len(self.names)

    def _label_maps(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(class map, instance map), 255 = void."""
        from PIL import Image

        if self.layout == "voc":
            paths = [self.root / "SegmentationClass" / f"{name}.png", self.root / "SegmentationObject" / f"{name}.png"]
            for p in paths:
                if not p.is_file():
                    raise FineposeError(f"{p}: missing segmentation PNG (instances need SegmentationObject/)")
            # Palette PNGs: the palette index is the class / instance number.
            return tuple(np.array(Image.open(p)) for p in paths)  # type: ignore[return-value]
        from scipy.io import loadmat

        out = []
        for sub, key in (("cls", "GTcls"), ("inst", "GTinst")):
            p = self.root / sub / f"{name}.mat"
            try:
                out.append(np.asarray(loadmat(str(p))[key][0, 0]["Segmentation"]))
            except (OSError, KeyError, IndexError, ValueError) as e:
                raise FineposeError(f"{p}: not an SBD {sub} file ({e})") from None
        return out[0], out[1]

    def __getitem__(self, i: int) -> Sample:
        from finepose.data.io import read_image

        name = self.names[i]
        img_dir = "JPEGImages" if self.layout == "voc" else "img"
        rgb = read_image(self.root / img_dir / f"{name}.jpg")
        cls, inst = self._label_maps(name)
        if cls.shape != rgb.shape[:2] or inst.shape != rgb.shape[:2]:
            raise FineposeError(f"{name}: segmentation size {cls.shape} differs from the image's {rgb.shape[:2]}")
        labels, masks = [], []
        for k in np.unique(inst):
            if k == 0 or k == 255:
                continue
            m = inst == k
            c = np.bincount(cls[m].ravel(), minlength=256)[1:21]
            if c.sum() == 0:
                continue
            labels.append(int(np.argmax(c)) + 1)
            masks.append(m)
        h, w = rgb.shape[:2]
        m_arr = np.array(masks, bool).reshape(-1, h, w)
        return Sample(rgb, np.array(labels, np.int64), masks_boxes(m_arr), m_arr, name)


def open_dataset(path: str | Path, split: str | None = None, obj_ids: Sequence[int] | None = None,
                 require_masks: bool = False):
    """A BOP folder (``models/`` or ``camera.json`` beside split folders) or VOC / SBD folder."""
    p = Path(path)
    if not p.is_dir():
        raise FineposeError(f"{p}: no such dataset folder")
    if (p / "JPEGImages").is_dir() or (p / "inst").is_dir():
        return VocSegDataset(p, split or "train")
    return BopSegDataset(p, split, obj_ids=obj_ids, require_masks=require_masks)


def augment(sample: Sample, rng: np.random.Generator, hflip: bool = False, scale_range: tuple[float, float] = (0.8, 1.25)) -> Sample:
    """A randomly changed copy: scale about a random centre (same image size, crop or pad),
    optional horizontal flip, brightness/contrast/colour jitter, blur and noise.
    Instances that leave the image are dropped."""
    import cv2

    img = sample.image
    h, w = img.shape[:2]
    s = float(np.exp(rng.uniform(*np.log(scale_range))))
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    A = np.array([[s, 0, cx - s * cx], [0, s, cy - s * cy]], np.float32)
    if hflip and rng.random() < 0.5:
        A = np.array([[-1, 0, w - 1], [0, 1, 0]], np.float32) @ np.vstack([A, [0, 0, 1]])
    out = cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    masks = None
    boxes = sample.boxes
    labels = sample.labels
    if sample.masks is not None and len(sample.masks):
        masks = np.stack([cv2.warpAffine(m.astype(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST) > 0 for m in sample.masks])
        keep = masks.reshape(len(masks), -1).sum(1) >= 16
        masks, labels = masks[keep], labels[keep]
        boxes = masks_boxes(masks)
    elif sample.masks is not None:
        masks = sample.masks
    x = out.astype(np.float32)
    x = (x - 128.0) * rng.uniform(0.75, 1.3) + 128.0 + rng.uniform(-25, 25)
    x *= rng.uniform(0.9, 1.1, 3)[None, None, :]
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.2))
    x += rng.normal(0, rng.uniform(0, 6), x.shape)
    return Sample(np.clip(x, 0, 255).astype(np.uint8), labels, boxes, masks, sample.key)
