"""Scores of instance segmentation (``finepose eval-seg``, ``finepose crf-tune``): mean IoU from a
VOC-style confusion matrix of class maps, and COCO mask and box AP (pycocotools)."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from finepose.cnn.crf import CrfParams
from finepose.cnn.infer import Instance, RawOutput, Segmenter


def class_map(shape: tuple[int, int], labels: Sequence[int], masks: Sequence[np.ndarray], order: Sequence[float] | None = None) -> np.ndarray:
    """(H, W) int class map (0 = background) painting masks in ascending ``order`` (the last
    painted wins; default: as given)."""
    out = np.zeros(shape, np.int32)
    idx = np.argsort(order, kind="stable") if order is not None else range(len(labels))
    for k in idx:
        out[masks[k]] = labels[k]
    return out


def confusion(gt: np.ndarray, pred: np.ndarray, n_classes: int) -> np.ndarray:
    """(n, n) pixel counts, rows true class, columns predicted."""
    return np.bincount(gt.ravel() * n_classes + pred.ravel(), minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def iou_per_class(conf: np.ndarray) -> np.ndarray:
    """IoU of each class from a confusion matrix (nan where the class appears in neither)."""
    tp = np.diag(conf).astype(float)
    union = conf.sum(0) + conf.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


@dataclass
class _Coco:
    gt_images: list = field(default_factory=list)
    gt_anns: list = field(default_factory=list)
    dets: list = field(default_factory=list)


def _rle(mask: np.ndarray) -> dict:
    from pycocotools import mask as mu

    r = mu.encode(np.asfortranarray(mask.astype(np.uint8)))
    r["counts"] = r["counts"].decode("ascii")
    return r


def coco_ap(store: _Coco, n_classes: int, iou_type: str) -> dict[str, float]:
    """AP (IoU 0.5:0.95), AP50 and AP75 of the stored detections (pycocotools)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if not store.dets:
        return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0}
    gt = COCO()
    gt.dataset = {"images": store.gt_images, "annotations": store.gt_anns,
                  "categories": [{"id": c, "name": str(c)} for c in range(1, n_classes + 1)]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes([{k: v for k, v in d.items() if iou_type == "segm" or k != "segmentation"} for d in store.dets])
        ev = COCOeval(gt, dt, iou_type)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = ev.stats
    return {"AP": round(float(max(s[0], 0)), 4), "AP50": round(float(max(s[1], 0)), 4), "AP75": round(float(max(s[2], 0)), 4)}


@dataclass
class SegScores:
    """One setting's scores. ``mean_iou`` over background + classes that appear; ``per_class_iou``
    by class name; mask figures are None on datasets without masks."""

    setting: str
    mean_iou: float | None
    per_class_iou: dict[str, float | None]
    mask_ap: dict[str, float] | None
    box_ap: dict[str, float]
    images: int
    net_s_per_image: float
    crf_s_per_image: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def evaluate_outputs(dataset, segmenter: Segmenter, outputs: Sequence[tuple[int, RawOutput]], crf: CrfParams | None,
                     setting: str, on_image: Callable[[], None] | None = None, iou_score_threshold: float | None = None,
                     ap: bool = True) -> SegScores:
    """Scores of the network's cached outputs ``[(dataset index, raw)]`` under one CRF setting.

    AP ranks every detection above the segmenter's threshold; mean IoU paints the class map with
    the detections above ``iou_score_threshold`` (default: the same), segmented on their own (with
    a CRF, one run among the confident ones only). ``ap=False`` skips AP (mean IoU alone)."""
    import time

    n = len(dataset.class_names) + 1
    conf = np.zeros((n, n), np.int64)
    store_m, store_b = _Coco(), _Coco()
    has_masks = dataset.has_masks
    iou_thr = segmenter.score_threshold if iou_score_threshold is None else iou_score_threshold
    crf_time = 0.0
    for k, (i, raw) in enumerate(outputs):
        s = dataset[i]
        h, w = s.image.shape[:2]
        t0 = time.perf_counter()
        inst: list[Instance] = segmenter.instances(s.image, raw, crf=crf, keep_empty=True) if ap else []
        crf_time += time.perf_counter() - t0 if crf is not None else 0.0
        if ap:
            _store_coco(store_m, store_b, k, s, inst, has_masks)
        if has_masks:
            if ap and (crf is None or iou_thr == segmenter.score_threshold):
                # Without a CRF each detection's mask is its own: the confident ones' are the same.
                painted = [d for d in inst if d.score >= iou_thr]
            else:
                painted = segmenter.instances(s.image, raw, crf=crf, score_threshold=iou_thr)
            gt_map = class_map((h, w), s.labels, s.masks)
            pred_map = class_map((h, w), [d.label for d in painted], [d.mask for d in painted], [d.score for d in painted])
            conf += confusion(gt_map, pred_map, n)
        if on_image is not None:
            on_image()
    names = ["background", *dataset.class_names]
    ious = iou_per_class(conf) if has_masks else None
    m = len(outputs) or 1
    return SegScores(
        setting=setting,
        mean_iou=round(float(np.nanmean(ious)), 4) if ious is not None else None,
        per_class_iou={nm: (None if np.isnan(v) else round(float(v), 4)) for nm, v in zip(names, ious)} if ious is not None else {},
        mask_ap=coco_ap(store_m, n - 1, "segm") if has_masks and ap else None,
        box_ap=coco_ap(store_b, n - 1, "bbox") if ap else {},
        images=len(outputs),
        net_s_per_image=round(float(np.mean([r.time_s for _, r in outputs])) if outputs else 0.0, 4),
        crf_s_per_image=round(crf_time / m, 4),
    )


def _store_coco(store_m: _Coco, store_b: _Coco, k: int, s, inst: Sequence[Instance], has_masks: bool) -> None:
    """One image's ground truth and detections in COCO form (boxes always, masks where known)."""
    h, w = s.image.shape[:2]
    for store in (store_m, store_b):
        store.gt_images.append({"id": k, "width": w, "height": h})
    for j, lab in enumerate(s.labels):
        x0, y0, x1, y1 = (float(v) for v in s.boxes[j])
        box = [x0, y0, x1 - x0, y1 - y0]
        base = {"id": len(store_b.gt_anns) + 1, "image_id": k, "category_id": int(lab), "bbox": box, "iscrowd": 0}
        store_b.gt_anns.append({**base, "area": box[2] * box[3]})
        if has_masks:
            store_m.gt_anns.append({**base, "area": float(s.masks[j].sum()), "segmentation": _rle(s.masks[j])})
    for d in inst:
        x0, y0, x1, y1 = d.box
        det = {"image_id": k, "category_id": d.label, "score": d.score, "bbox": [x0, y0, x1 - x0, y1 - y0]}
        store_b.dets.append(det)
        if has_masks:
            store_m.dets.append({**det, "segmentation": _rle(d.mask)})


def network_outputs(dataset, segmenter: Segmenter, indices: Sequence[int], on_image: Callable[[], None] | None = None) -> list[tuple[int, RawOutput]]:
    """The network's raw output on each of ``dataset[indices]`` (computed once, scored many ways)."""
    out = []
    for i in indices:
        out.append((int(i), segmenter.raw(dataset[int(i)].image)))
        if on_image is not None:
            on_image()
    return out


def check_classes(dataset, segmenter: Segmenter, where: str) -> None:
    """The dataset's classes must be the network's (same names, same order)."""
    from finepose.errors import FineposeError

    if list(dataset.class_names) != segmenter.class_names:
        raise FineposeError(f"{segmenter.weights}: weights for classes {segmenter.class_names}, but {where} has "
                            f"{list(dataset.class_names)}")


def crf_tune(dataset, segmenter: Segmenter, outputs: Sequence[tuple[int, RawOutput]], grid: Sequence[CrfParams],
             on_setting: Callable[[], None] | None = None) -> tuple[CrfParams, list[tuple[CrfParams, float]]]:
    """The grid setting with the best mean IoU on the validation outputs, and every setting's."""
    scored = []
    for p in grid:
        scored.append((p, evaluate_outputs(dataset, segmenter, outputs, p, "tune", ap=False).mean_iou or 0.0))
        if on_setting is not None:
            on_setting()
    best = max(scored, key=lambda x: x[1])[0]
    return best, scored
