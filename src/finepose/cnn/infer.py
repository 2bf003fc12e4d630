"""Instance masks from a trained network (``finepose segment``), optionally refined by the dense CRF,
and their use as region proposals for the pose pipeline."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from finepose.cnn.crf import CrfParams, dense_crf
from finepose.errors import FineposeError
from finepose.propose.proposal import Proposal


@dataclass
class Instance:
    """One detected instance.

    Attributes:
        label: class index 1..C of the network; name: its class name; obj_id: the object id for
            networks trained on BOP objects (else None).
        score: detection confidence (0..1).
        box: ``(x0, y0, x1, y1)`` px of the detector's box.
        mask: (H, W) bool visible mask.
    """

    label: int
    name: str
    obj_id: int | None
    score: float
    box: tuple[float, float, float, float]
    mask: np.ndarray


@dataclass
class RawOutput:
    """The network's output for one image, before thresholds and CRF (numpy, image size).

    ``probs``: (N, H, W) object probability of each detection (deconv: its mask head pasted in its
    box; vkn: its class's probability in its box); ``semantic``: (C+1, H, W) class probabilities
    (vkn variants only)."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    probs: np.ndarray
    semantic: np.ndarray | None
    time_s: float


class Segmenter:
    """A trained network ready to segment images.

    Args:
        weights: checkpoint (``finepose train-seg``).
        device: ``cpu`` or ``cuda``.
        score_threshold: detections below this confidence are dropped.
        crf: dense-CRF settings, or None for the network's masks as they are.
        variant: when given, the checkpoint must be of this variant.
        threads: CPU threads for torch (None: torch's default).

    Create it before the process's first render: loading torch (its triton library) after Mesa's
    EGL driver has loaded its LLVM crashes the process.
    """

    def __init__(self, weights: str | Path, device: str = "cpu", score_threshold: float = 0.5, crf: CrfParams | None = None,
                 variant: str | None = None, threads: int | None = None):
        import torch

        from finepose.cnn.checkpoint import load_net
        from finepose.cnn.train import _check_device

        if threads:
            torch.set_num_threads(int(threads))
        self.device = _check_device(device)
        self.net, self.spec = load_net(weights, variant=variant, device=self.device)
        self.weights = Path(weights)
        self.score_threshold = float(score_threshold)
        self.crf = crf

    @property
    def class_names(self) -> list[str]:
        return list(self.spec.class_names)

    def raw(self, image: np.ndarray) -> RawOutput:
        """Run the network on (H, W, 3) uint8 RGB."""
        import torch

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise FineposeError(f"segment: the image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        t0 = time.perf_counter()
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0).to(self.device)
        with torch.inference_mode():
            out = self.net([x])[0]
        sem = out.get("semantic")
        return RawOutput(out["boxes"].cpu().numpy(), out["labels"].cpu().numpy(), out["scores"].cpu().numpy(),
                         out["masks"][:, 0].cpu().numpy(), None if sem is None else sem.cpu().numpy(), time.perf_counter() - t0)

    def instances(self, image: np.ndarray, raw: RawOutput, crf: CrfParams | None | str = "default",
                  keep_empty: bool = False, score_threshold: float | None = None) -> list[Instance]:
        """Instances of a raw output, best first (``crf``: "default" uses the segmenter's setting;
        ``score_threshold`` None: the segmenter's). Detections whose mask comes out empty are
        dropped unless ``keep_empty`` (box scores count every detection)."""
        crf = self.crf if crf == "default" else crf
        thr = self.score_threshold if score_threshold is None else score_threshold
        keep = np.flatnonzero(raw.scores >= thr)
        keep = keep[np.argsort(-raw.scores[keep], kind="stable")]
        if len(keep) == 0:
            return []
        h, w = image.shape[:2]
        boxes, labels = raw.boxes[keep], raw.labels[keep]
        if raw.semantic is not None:
            sem = raw.semantic if crf is None else dense_crf(image, raw.semantic, crf)
            cls = sem.argmax(0)
            masks = np.zeros((len(keep), h, w), bool)
            for k, (b, lab) in enumerate(zip(boxes, labels)):
                x0, y0 = max(int(b[0]), 0), max(int(b[1]), 0)
                x1, y1 = min(int(np.ceil(b[2])), w), min(int(np.ceil(b[3])), h)
                masks[k, y0:y1, x0:x1] = cls[y0:y1, x0:x1] == lab
        else:
            probs = raw.probs[keep]
            if crf is None:
                masks = probs >= 0.5
            else:
                # One label per instance plus background, so the CRF also settles which of two
                # overlapping instances owns a pixel.
                bg = np.prod(1.0 - probs, axis=0)
                q = dense_crf(image, np.concatenate([bg[None], probs]), crf)
                lab = q.argmax(0)
                masks = np.stack([lab == k + 1 for k in range(len(keep))])
        out = []
        for k, i in enumerate(keep):
            if not keep_empty and not masks[k].any():
                continue
            lab = int(labels[k])
            obj = self.spec.obj_ids[lab - 1] if self.spec.obj_ids else None
            out.append(Instance(lab, self.spec.class_names[lab - 1], obj, float(raw.scores[i]), tuple(float(v) for v in boxes[k]), masks[k]))
        return out

    def segment(self, image: np.ndarray) -> list[Instance]:
        """Instances in (H, W, 3) uint8 RGB, best first."""
        return self.instances(image, self.raw(image))

    def proposals(self, image: np.ndarray, obj_ids: Sequence[int] | None = None,
                  instances: Sequence[Instance] | None = None) -> list[Proposal]:
        """Instances (``instances``, default: :meth:`segment`'s) as region proposals of the pose
        pipeline (one candidate object each), for the objects ``obj_ids`` (default: all the
        network knows)."""
        if not self.spec.obj_ids:
            raise FineposeError(f"{self.weights}: a network of classes {self.spec.class_names[:3]}..., not of object ids; "
                                "it cannot propose objects for pose estimation")
        from finepose.propose.proposal import mask_box

        out = []
        for inst in self.segment(image) if instances is None else instances:
            if obj_ids is not None and inst.obj_id not in obj_ids:
                continue
            box = mask_box(inst.mask)
            out.append(Proposal(inst.mask, box, inst.score, [(int(inst.obj_id), inst.score)], source="cnn"))
        return out

    def check_objects(self, obj_ids: Sequence[int], where: str) -> None:
        """Raise unless the network knows at least one of ``obj_ids`` (``where`` names their source)."""
        known = set(self.spec.obj_ids or [])
        if not known & set(obj_ids):
            raise FineposeError(f"{self.weights}: weights for objects {sorted(known) or self.spec.class_names[:5]}, "
                                f"none of {where}'s {sorted(obj_ids)}")


def draw_instances(image: np.ndarray, instances: Sequence[Instance]) -> np.ndarray:
    """(H, W, 3) uint8 overlay: each instance's mask tinted, outlined, with its name and score."""
    import cv2

    out = image.copy()
    rng = np.random.default_rng(7)
    for inst in reversed(list(instances)):
        color = np.array(rng.uniform(60, 255, 3))
        m = inst.mask
        out[m] = (0.45 * out[m] + 0.55 * color).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, tuple(int(c) for c in color), 2)
        x0, y0 = int(inst.box[0]), int(inst.box[1])
        cv2.putText(out, f"{inst.name} {inst.score:.2f}", (x0, max(12, y0 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out
