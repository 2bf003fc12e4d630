"""Checkpoints of the segmentation networks: one ``.pt`` file (a dict of tensors and plain values,
loaded with ``weights_only``), written atomically so an interrupted save never leaves a corrupt file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from finepose.data.io import atomic_path
from finepose.errors import FineposeError

FORMAT = "finepose-seg"
VERSION = 1


@dataclass
class NetSpec:
    """What a checkpoint's network is: enough to build it again."""

    variant: str
    backbone: str
    class_names: list[str]
    obj_ids: list[int] | None = None
    min_side_px: int = 480
    max_side_px: int = 640
    rois_per_image: int = 128

    def build(self):
        from finepose.cnn.nets import SegNet

        return SegNet(self.variant, self.backbone, len(self.class_names), min_side_px=self.min_side_px,
                      max_side_px=self.max_side_px, rois_per_image=self.rois_per_image)

    def same_network(self, other: "NetSpec") -> bool:
        """Whether weights of ``other`` fit this network (variant, backbone and classes; the input
        scale and RoI count may differ)."""
        return (self.variant, self.backbone, self.class_names) == (other.variant, other.backbone, other.class_names)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Checkpoint:
    spec: NetSpec
    state_dict: dict[str, torch.Tensor]
    iteration: int = 0
    losses: list[dict[str, float]] = field(default_factory=list)
    train_config: dict[str, Any] = field(default_factory=dict)
    optimizer: dict[str, Any] | None = None
    complete: bool = False


def save_checkpoint(path: str | Path, ckpt: Checkpoint, half: bool = False) -> None:
    """Write ``ckpt`` to ``path``; ``half`` stores floating-point weights in fp16 (no optimizer)."""
    state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in ckpt.state_dict.items()}
    data = {
        "format": FORMAT, "version": VERSION, "spec": ckpt.spec.to_dict(), "state_dict": state,
        "iteration": ckpt.iteration, "losses": ckpt.losses, "train_config": ckpt.train_config,
        "optimizer": None if half else ckpt.optimizer, "complete": ckpt.complete,
    }
    with atomic_path(path) as tmp:
        torch.save(data, tmp)


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint, with a one-line error for a missing, corrupt or foreign file."""
    p = Path(path)
    if not p.is_file():
        raise FineposeError(f"{p}: no such weights file")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds (UnpicklingError, RuntimeError, EOFError) for bad files
        raise FineposeError(f"{p}: not a readable checkpoint (corrupt or truncated: {type(e).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise FineposeError(f"{p}: not a finepose segmentation checkpoint")
    if data.get("version") != VERSION:
        raise FineposeError(f"{p}: checkpoint version {data.get('version')} (this finepose reads {VERSION})")
    try:
        spec = NetSpec(**data["spec"])
    except TypeError as e:
        raise FineposeError(f"{p}: bad network description in the checkpoint ({e})") from None
    return Checkpoint(spec, data["state_dict"], int(data.get("iteration", 0)), list(data.get("losses", [])),
                      dict(data.get("train_config", {})), data.get("optimizer"), bool(data.get("complete", False)))


def load_net(path: str | Path, variant: str | None = None, device: str = "cpu"):
    """The network of a checkpoint in eval mode (fp32), and its :class:`NetSpec`. ``variant``, when
    given, must match the checkpoint's."""
    ckpt = load_checkpoint(path)
    if variant is not None and variant != ckpt.spec.variant:
        raise FineposeError(f"{path}: weights of variant {ckpt.spec.variant!r}, not {variant!r}")
    net = ckpt.spec.build()
    load_state(net, ckpt, path)
    return net.to(device).eval(), ckpt.spec


def load_state(net, ckpt: Checkpoint, path: str | Path) -> None:
    """Load a checkpoint's weights (fp16 or fp32) into ``net``, naming the file when they don't fit."""
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt.state_dict.items()}
    try:
        net.load_state_dict(state)
    except RuntimeError as e:
        raise FineposeError(f"{path}: weights do not fit a {ckpt.spec.variant}/{ckpt.spec.backbone} network "
                            f"({str(e).splitlines()[1].strip() if len(str(e).splitlines()) > 1 else e})") from None


def export_weights(src: str | Path, dst: str | Path) -> Path:
    """A deployable copy of a checkpoint: fp16 weights, no optimizer state (about a quarter of
    the training checkpoint's size); loads like any checkpoint."""
    ckpt = load_checkpoint(src)
    save_checkpoint(dst, ckpt, half=True)
    return Path(dst)
