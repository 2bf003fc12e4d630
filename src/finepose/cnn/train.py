"""Training of the segmentation networks (``finepose train-seg``): the thesis's schedule by
default, on-the-fly augmentation, atomic checkpoints every few iterations and resume."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from finepose.cnn.checkpoint import Checkpoint, NetSpec, load_checkpoint, load_state, save_checkpoint
from finepose.cnn.datasets import Sample, augment
from finepose.errors import FineposeError


OPTIMIZERS = ("sgd", "adamw")


@dataclass
class TrainConfig:
    """Training settings. Defaults are the thesis's schedule (Fast R-CNN's): 2 images per batch,
    128 RoIs per image, SGD with lr 0.001 divided by 10 every 2000 iterations, 10x lr on the last
    layers, momentum 0.9, weight decay 0.0005.

    Attributes:
        optimizer: ``sgd`` (the thesis: momentum SGD) or ``adamw`` (Adam with decoupled weight
            decay; ``momentum`` unused), the same lr schedule either way.
        iterations: total SGD steps (None: ``epochs`` passes over the data).
        time_budget_min: stop (with a checkpoint, resumable) after this many minutes of this run.
        warmup: iterations of linear lr ramp from lr/10 (0: none; helps from random weights).
        clip_grad_norm: gradient-norm cap (a guard against the first steps from random weights).
        checkpoint_every: iterations between checkpoints.
        keep_every: also keep a copy ``<out>.itNNNNN.pt`` every this many iterations.
        mask_rois_per_image: the mask branch trains on at most this many of an image's positive
            RoIs, drawn at random (None: all, up to a quarter of ``rois_per_image``; see
            :class:`~finepose.cnn.nets.SegRoIHeads`).
        from_weights: start from the whole network of this finepose checkpoint or weights file
            (the same variant, backbone and classes) instead of random weights: fine-tuning, e.g.
            the shipped network on scenes of one's own; the schedule starts at iteration 0.
    """

    variant: str = "deconv"
    backbone: str = "resnet18"
    optimizer: str = "sgd"
    epochs: float = 1.0
    iterations: int | None = None
    batch_size: int = 2
    rois_per_image: int = 128
    lr: float = 0.001
    lr_step: int = 2000
    lr_gamma: float = 0.1
    last_layer_lr_mult: float = 10.0
    momentum: float = 0.9
    weight_decay: float = 0.0005
    warmup: int = 0
    clip_grad_norm: float = 10.0
    min_side_px: int = 480
    max_side_px: int = 640
    hflip: bool = False
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    checkpoint_every: int = 50
    keep_every: int | None = None
    time_budget_min: float | None = None
    mask_rois_per_image: int | None = None
    from_weights: str | None = None

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.rois_per_image < 1:
            raise FineposeError("--batch-size and --rois-per-image must be at least 1")
        if self.mask_rois_per_image is not None and self.mask_rois_per_image < 1:
            raise FineposeError("--mask-rois-per-image must be at least 1")
        if self.lr <= 0 or self.lr_step < 1:
            raise FineposeError("--lr must be positive and --lr-step at least 1")
        if self.iterations is None and self.epochs <= 0:
            raise FineposeError("--epochs must be positive")
        if self.optimizer not in OPTIMIZERS:
            raise FineposeError(f"--optimizer must be one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}")
        if self.weight_decay < 0 or self.last_layer_lr_mult <= 0:
            raise FineposeError("--weight-decay must be >= 0 and --last-layer-lr-mult positive")

    def total_iterations(self, n_images: int) -> int:
        if self.iterations is not None:
            return int(self.iterations)
        return max(1, math.ceil(self.epochs * n_images / self.batch_size))

    def lr_at(self, it: int) -> float:
        lr = self.lr * self.lr_gamma ** (it // self.lr_step)
        if it < self.warmup:
            lr *= 0.1 + 0.9 * it / self.warmup
        return lr


def sample_tensors(sample: Sample, device: str) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The network's input (3, H, W) in [0, 1] and target dict of a sample."""
    img = torch.from_numpy(np.ascontiguousarray(sample.image)).permute(2, 0, 1).float().div_(255.0).to(device)
    target = {"boxes": torch.from_numpy(sample.boxes.astype(np.float32)).reshape(-1, 4).to(device),
              "labels": torch.from_numpy(sample.labels.astype(np.int64)).to(device)}
    if sample.masks is not None:
        target["masks"] = torch.from_numpy(sample.masks.astype(np.uint8)).to(device)
    return img, target


def _check_device(device: str) -> str:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise FineposeError(f"--device {device}: no CUDA GPU is available here")
    if not (device == "cpu" or device.startswith("cuda")):
        raise FineposeError(f"--device must be cpu or cuda[:N], got {device!r}")
    return device


def train_seg(dataset, out: str | Path, config: TrainConfig, init_weights: str | Path | None = None,
              restart: bool = False, on_iteration: Callable[[int, int, dict[str, float]], None] | None = None) -> Checkpoint:
    """Train ``config.variant`` on ``dataset`` (a :mod:`finepose.cnn.datasets` dataset with masks)
    and write the checkpoint to ``out``; an unfinished checkpoint already at ``out`` is resumed
    (``restart`` ignores it). Returns the final checkpoint. ``on_iteration(it, total, losses)`` is
    called after each step."""
    out = Path(out)
    device = _check_device(config.device)
    if not dataset.has_masks:
        raise FineposeError("the training dataset has no instance masks")
    if config.threads:
        torch.set_num_threads(config.threads)
    spec = NetSpec(config.variant, config.backbone, list(dataset.class_names), dataset.obj_ids,
                   config.min_side_px, config.max_side_px, config.rois_per_image)
    torch.manual_seed(config.seed)
    net = spec.build()
    start, losses, opt_state = 0, [], None
    if out.exists() and not restart:
        ck = load_checkpoint(out)
        if not ck.spec.same_network(spec):
            raise FineposeError(f"{out}: holds a {ck.spec.variant}/{ck.spec.backbone} network for classes "
                                f"{ck.spec.class_names}, not this run's; pass --restart to replace it")
        was = ck.train_config.get("optimizer", "sgd")  # checkpoints from before the option were all SGD
        if was != config.optimizer:
            raise FineposeError(f"{out}: was trained with --optimizer {was}, not {config.optimizer}; "
                                "resume with the same optimizer or pass --restart")
        load_state(net, ck, out)
        start, losses, opt_state = ck.iteration, ck.losses, ck.optimizer
    elif config.from_weights is not None:
        if init_weights is not None:
            raise FineposeError("--from-weights and --init-weights exclude each other: the first holds the backbone too")
        ck = load_checkpoint(config.from_weights)
        if not ck.spec.same_network(spec):
            raise FineposeError(f"{config.from_weights}: holds a {ck.spec.variant}/{ck.spec.backbone} network for classes "
                                f"{ck.spec.class_names}, not a {spec.variant}/{spec.backbone} one for {spec.class_names}")
        load_state(net, ck, config.from_weights)
    elif init_weights is not None:
        net.backbone.load_pretrained(init_weights)
    net.roi_heads.mask_rois_per_image = config.mask_rois_per_image
    net.to(device).train()
    last = {id(p) for p in net.last_layers()}
    groups = [{"params": [p for p in net.parameters() if id(p) not in last], "mult": 1.0},
              {"params": [p for p in net.parameters() if id(p) in last], "mult": config.last_layer_lr_mult}]
    if config.optimizer == "adamw":
        opt = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)
    else:
        opt = torch.optim.SGD(groups, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)
    if opt_state is not None:
        opt.load_state_dict(opt_state)
    total = config.total_iterations(len(dataset))
    n = len(dataset)

    def ckpt(it: int, complete: bool) -> Checkpoint:
        return Checkpoint(spec, net.state_dict(), it, losses, asdict(config), opt.state_dict(), complete)

    t0 = time.monotonic()
    it = start
    try:
        while it < total:
            # The sample order of an epoch depends on the seed and epoch only: a resumed run sees
            # the same batches as an uninterrupted one.
            epoch, pos = divmod(it * config.batch_size, n)
            order = np.random.default_rng([config.seed, epoch]).permutation(n)
            idx = [order[(pos + k) % n] for k in range(config.batch_size)]
            rng = np.random.default_rng([config.seed, it, 1])
            # The RoI samplers draw from torch's generator: seeded per step, so a resumed run
            # continues exactly as an uninterrupted one.
            torch.manual_seed(int(rng.integers(2**62)))
            batch = [sample_tensors(augment(dataset[int(i)], rng, hflip=config.hflip), device) for i in idx]
            lr = config.lr_at(it)
            for g in opt.param_groups:
                g["lr"] = lr * g["mult"]
            loss_dict = net([b[0] for b in batch], [b[1] for b in batch])
            loss = sum(loss_dict.values())
            if not torch.isfinite(loss):
                raise FineposeError(f"training diverged at iteration {it} (loss {float(loss)}); lower --lr")
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), config.clip_grad_norm)
            opt.step()
            it += 1
            rec = {k: round(float(v.detach()), 5) for k, v in loss_dict.items()}
            rec["loss"] = round(float(loss.detach()), 5)
            rec["lr"] = lr
            losses.append(rec)
            if on_iteration is not None:
                on_iteration(it, total, rec)
            if it % config.checkpoint_every == 0:
                save_checkpoint(out, ckpt(it, False))
            if config.keep_every and it % config.keep_every == 0:
                save_checkpoint(out.with_name(f"{out.stem}.it{it:05d}{out.suffix}"), ckpt(it, False))
            if config.time_budget_min is not None and time.monotonic() - t0 > 60.0 * config.time_budget_min:
                break
    except KeyboardInterrupt:
        save_checkpoint(out, ckpt(it, False))
        raise
    final = ckpt(it, it >= total)
    save_checkpoint(out, final)
    return final


def config_from_options(**options) -> TrainConfig:
    """A :class:`TrainConfig` from keyword options, naming an unknown one."""
    names = {f.name for f in fields(TrainConfig)}
    bad = sorted(set(options) - names)
    if bad:
        raise FineposeError(f"unknown training option(s): {', '.join(bad)}")
    return TrainConfig(**options)


def plot_losses(losses: list[dict[str, float]], path: str | Path, title: str = "") -> None:
    """Loss curves (each term and the total, smoothed over 25 iterations) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from finepose.data.io import atomic_path

    keys = [k for k in (losses[0] if losses else {}) if k.startswith("loss")]
    fig, ax = plt.subplots(figsize=(7, 4))
    for k in keys:
        v = np.array([r[k] for r in losses])
        w = min(25, len(v))
        s = np.convolve(v, np.ones(w) / w, mode="valid")
        ax.plot(np.arange(len(s)) + w, s, label=k, lw=2 if k == "loss" else 1)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (25-iteration mean)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
