"""The CNN region-proposal networks of the thesis's chapter 4 (SPEC §4), on torchvision parts.

Every variant is one :class:`SegNet`: a backbone, a 1x1 "neck" to 256 channels, a Faster R-CNN
detector on the last (stride-16) feature map (region proposal network + Fast R-CNN box head with
classification and smooth-L1 box regression) and a mask branch that depends on the variant:

- ``deconv``: a deconvolution network per RoI (:class:`DeconvMaskHead`): convolutions and a
  max-pooling that records its switches, then learned deconvolutions and an unpooling with those
  switches, and a two-way (background / object) pixel softmax per class.
- ``vkn-hole``: the variable-kernel block (:class:`VknBlock`): parallel atrous convolutions of
  several kernel sizes on the last feature map whose class scores are summed, a semantic
  (per-pixel class) segmentation of the whole image; instances are the detector's boxes cut out of
  it.
- ``vkn-hole-skip``: the same plus the skip architecture: a 1x1 convolution after each pooling
  stage of the backbone, upsampled and summed with the block's scores.

All variants train with one multi-task loss: RPN objectness + RPN box regression + box class + box
regression + the mask branch's pixel softmax.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.roi_heads import RoIHeads, maskrcnn_inference, maskrcnn_loss
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.models.detection.transform import GeneralizedRCNNTransform, resize_boxes
from torchvision.ops import MultiScaleRoIAlign

from finepose.errors import FineposeError

VARIANTS = ("deconv", "vkn-hole", "vkn-hole-skip")
BACKBONES = ("vgg16", "resnet18", "mobilenet_v3")
NECK_CHANNELS = 256
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


class Backbone(nn.Module):
    """A torchvision classification network cut into stages; ``forward`` returns each stage's
    output, the last at stride 16 (``stage_channels`` gives their widths, ``stage_strides``)."""

    def __init__(self, name: str, _full: bool = False):
        super().__init__()
        import torchvision.models as tvm

        full = None
        if name == "vgg16":
            full = tvm.vgg16(weights=None)
            f = full.features
            # conv1-2 + pool (s4), conv3 + pool (s8), conv4 + pool (s16), conv5 without pool5 (s16),
            # as Faster R-CNN's VGG16.
            self.stages = nn.ModuleList([f[:10], f[10:17], f[17:24], f[24:30]])
            self.stage_channels = [128, 256, 512, 512]
            self.stage_strides = [4, 8, 16, 16]
        elif name == "resnet18":
            r = full = tvm.resnet18(weights=None)
            # layer4 (stride 32) is left out: the objects are small, the box head pools at stride 16.
            self.stages = nn.ModuleList([nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1), r.layer2, r.layer3])
            self.stage_channels = [64, 128, 256]
            self.stage_strides = [4, 8, 16]
        elif name == "mobilenet_v3":
            full = tvm.mobilenet_v3_large(weights=None, dilated=True)
            f = full.features  # last stage dilated: stride 16
            self.stages = nn.ModuleList([f[:4], f[4:7], f[7:]])
            self.stage_channels = [24, 40, 960]
            self.stage_strides = [4, 8, 16]
        else:
            raise FineposeError(f"--backbone must be one of {', '.join(BACKBONES)}, got {name!r}")
        self.name = name
        if _full:  # kept (unregistered) only to load a whole torchvision state dict into the stages
            object.__setattr__(self, "_full", full)

    def load_pretrained(self, path) -> None:
        """Backbone weights from a local torchvision state-dict file (e.g. ImageNet weights a user
        has; nothing is downloaded)."""
        from pathlib import Path

        p = Path(path)
        if not p.is_file():
            raise FineposeError(f"{p}: no such --init-weights file")
        try:
            state = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:
            raise FineposeError(f"{p}: not a readable state dict ({type(e).__name__})") from None
        fresh = Backbone(self.name, _full=True)
        try:
            if not isinstance(state, dict) or not set(state) & set(fresh._full.state_dict()):
                raise FineposeError(f"{p}: no {self.name} weights in this file")
            fresh._full.load_state_dict(state, strict=False)
        except RuntimeError as e:
            raise FineposeError(f"{p}: not {self.name} weights ({str(e).splitlines()[0]})") from None
        self.stages.load_state_dict(fresh.stages.state_dict())

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for s in self.stages:
            x = s(x)
            out.append(x)
        return out


class DeconvMaskHead(nn.Module):
    """Deconvolution network on a 14x14 RoI feature: conv, conv, max-pool (switches kept) to 7x7,
    a 7x7 convolution to a 1x1 bottleneck, a 7x7 deconvolution, unpooling with the switches back
    to 14x14, deconvolution, and a stride-2 deconvolution to 28x28. Batch normalisation after
    every (de)convolution, as DeconvNet (Noh et al. 2015)."""

    def __init__(self, in_channels: int = NECK_CHANNELS, width: int = 128):
        super().__init__()

        def block(conv: nn.Module, ch: int) -> nn.Sequential:
            return nn.Sequential(conv, nn.BatchNorm2d(ch), nn.ReLU(inplace=True))

        self.conv1 = block(nn.Conv2d(in_channels, width, 3, padding=1), width)
        self.conv2 = block(nn.Conv2d(width, width, 3, padding=1), width)
        self.pool = nn.MaxPool2d(2, 2, return_indices=True)
        # DeconvNet's fully connected bottleneck: a 7x7 convolution to 1x1, a 7x7 deconvolution back.
        self.fc = block(nn.Conv2d(width, 2 * width, 7), 2 * width)
        self.deconv_fc = block(nn.ConvTranspose2d(2 * width, width, 7), width)
        self.unpool = nn.MaxUnpool2d(2, 2)
        self.deconv2 = block(nn.ConvTranspose2d(width, width, 3, padding=1), width)
        self.deconv1 = block(nn.ConvTranspose2d(width, width, 2, stride=2), width)
        self.out_channels = width
        relu_init(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv2(self.conv1(x))
        size = x.shape[-2:]
        x, switches = self.pool(x)
        x = self.deconv_fc(self.fc(x))
        x = self.unpool(x, switches, output_size=size)
        return self.deconv1(self.deconv2(x))


class PixelSoftmaxPredictor(nn.Module):
    """Two scores (background, object) per class and pixel. torchvision's mask loss and inference
    apply a sigmoid to one logit per class; the logit ``object - background`` makes that sigmoid
    exactly the two-way softmax."""

    def __init__(self, in_channels: int, num_classes: int):
        super().__init__()
        self.scores = nn.Conv2d(in_channels, 2 * num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.scores(x)
        return s[:, 1::2] - s[:, 0::2]


class VknBlock(nn.Module):
    """Variable-kernel block: parallel atrous convolutions of several kernel sizes, each followed by
    a 1x1 classifier; the branches' class scores are summed."""

    def __init__(self, in_channels: int, num_classes: int, kernels: tuple[tuple[int, int], ...] = ((3, 1), (3, 2), (5, 2), (7, 3)),
                 width: int = 128):
        super().__init__()
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Conv2d(in_channels, width, k, padding=d * (k - 1) // 2, dilation=d), nn.ReLU(inplace=True),
                          nn.Conv2d(width, num_classes, 1))
            for k, d in kernels
        )
        relu_init(self)
        for b in self.branches:  # classifiers start small: four summed branches of large scores diverge
            nn.init.normal_(b[-1].weight, std=0.01)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([b(x) for b in self.branches]).sum(0)


class SemanticHead(nn.Module):
    """Per-pixel class scores (background + objects) at the input resolution."""

    def __init__(self, stage_channels: list[int], num_classes: int, skip: bool):
        super().__init__()
        self.vkn = VknBlock(NECK_CHANNELS, num_classes)
        # One skip per pooling stage before the last (the last feeds the block through the neck).
        self.skips = nn.ModuleList(nn.Conv2d(c, num_classes, 1) for c in stage_channels[:-1]) if skip else None

    def forward(self, neck: torch.Tensor, stages: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        scores = self.vkn(neck)
        if self.skips is not None:
            fine = stages[0].shape[-2:]
            scores = F.interpolate(scores, size=fine, mode="bilinear", align_corners=False)
            for conv, s in zip(self.skips, stages[:-1]):
                scores = scores + F.interpolate(conv(s), size=fine, mode="bilinear", align_corners=False)
        return F.interpolate(scores, size=size, mode="bilinear", align_corners=False)


class SegRoIHeads(RoIHeads):
    """torchvision's RoI heads with the mask branch trained on at most ``mask_rois_per_image``
    positive RoIs per image (None: all of them, as torchvision). Of 128 sampled RoIs up to 32
    are positive, mostly overlapping boxes of the same few objects, and the deconvolution head on
    each was 40% of a training step's forward time (one thread, a network that finds the objects);
    a random subset of them teaches the masks nearly as much. Inference is torchvision's."""

    mask_rois_per_image: int | None = None

    def has_mask(self) -> bool:
        return False  # the mask branch runs in forward below, not in torchvision's

    def select_training_samples(self, proposals, targets):
        sampled = super().select_training_samples(proposals, targets)
        self._sampled = sampled  # (proposals, matched indices, labels, regression targets)
        return sampled

    def forward(self, features, proposals, image_shapes, targets=None):
        result, losses = super().forward(features, proposals, image_shapes, targets)
        if not super().has_mask():  # torchvision's test: are the mask modules there?
            return result, losses
        if self.training:
            props, matched, labels, _ = self._sampled
            del self._sampled
            mask_props, pos_matched = [], []
            cap = self.mask_rois_per_image
            for p, m, lab in zip(props, matched, labels):
                pos = torch.where(lab > 0)[0]
                if cap is not None and len(pos) > cap:
                    pos = pos[torch.randperm(len(pos), device=pos.device)[:cap]]
                mask_props.append(p[pos])
                pos_matched.append(m[pos])
            logits = self.mask_predictor(self.mask_head(self.mask_roi_pool(features, mask_props, image_shapes)))
            losses["loss_mask"] = maskrcnn_loss(logits, mask_props, [t["masks"] for t in targets],
                                                [t["labels"] for t in targets], pos_matched)
            return result, losses
        boxes = [r["boxes"] for r in result]
        logits = self.mask_predictor(self.mask_head(self.mask_roi_pool(features, boxes, image_shapes)))
        for probs, r in zip(maskrcnn_inference(logits, [r["labels"] for r in result]), result):
            r["masks"] = probs
        return result, losses


class SegNet(nn.Module):
    """Detector + instance masks (see the module's docstring).

    Args:
        variant: ``deconv``, ``vkn-hole`` or ``vkn-hole-skip``.
        backbone: ``vgg16``, ``resnet18`` or ``mobilenet_v3``.
        num_classes: object classes, background not counted.
        min_side_px, max_side_px: images are scaled so that their short side is ``min_side_px``
            (long side at most ``max_side_px``) before the network.
        rois_per_image: RoIs sampled per image for the box and mask losses (thesis: 128).

    ``forward(images, targets)`` takes a list of (3, H, W) float tensors in [0, 1] and, in training,
    targets with ``boxes`` (N, 4) x0 y0 x1 y1 px, ``labels`` (N,) in 1..num_classes and ``masks``
    (N, H, W) uint8; it returns the loss dict in training and, in eval mode, per image a dict with
    ``boxes``, ``labels``, ``scores`` and ``masks`` (N, 1, H, W) object probabilities.
    """

    def __init__(self, variant: str, backbone: str, num_classes: int, min_side_px: int = 480, max_side_px: int = 640,
                 rois_per_image: int = 128, detections_per_image: int = 20):
        super().__init__()
        if variant not in VARIANTS:
            raise FineposeError(f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
        if num_classes < 1:
            raise FineposeError("a segmentation network needs at least one object class")
        self.variant = variant
        self.num_classes = num_classes
        self.backbone = Backbone(backbone)
        self.neck = nn.Sequential(nn.Conv2d(self.backbone.stage_channels[-1], NECK_CHANNELS, 1), nn.ReLU(inplace=True))
        relu_init(self.neck)
        self.transform = GeneralizedRCNNTransform(min_side_px, max_side_px, IMAGENET_MEAN, IMAGENET_STD)
        anchors = AnchorGenerator(sizes=((24, 48, 96, 192, 384),), aspect_ratios=((0.5, 1.0, 2.0),))
        self.rpn = RegionProposalNetwork(
            anchors, RPNHead(NECK_CHANNELS, anchors.num_anchors_per_location()[0]),
            fg_iou_thresh=0.7, bg_iou_thresh=0.3, batch_size_per_image=256, positive_fraction=0.5,
            pre_nms_top_n={"training": 2000, "testing": 600}, post_nms_top_n={"training": 600, "testing": 150},
            nms_thresh=0.7,
        )
        box_pool = MultiScaleRoIAlign(["0"], output_size=7, sampling_ratio=1)
        mask_kw = {}
        if variant == "deconv":
            head = DeconvMaskHead()
            mask_kw = dict(mask_roi_pool=MultiScaleRoIAlign(["0"], output_size=14, sampling_ratio=1), mask_head=head,
                           mask_predictor=PixelSoftmaxPredictor(head.out_channels, num_classes + 1))
        self.roi_heads = SegRoIHeads(
            box_pool, TwoMLPHead(NECK_CHANNELS * 7 * 7, 256), FastRCNNPredictor(256, num_classes + 1),
            fg_iou_thresh=0.5, bg_iou_thresh=0.5, batch_size_per_image=rois_per_image, positive_fraction=0.25,
            bbox_reg_weights=None, score_thresh=0.05, nms_thresh=0.5, detections_per_img=detections_per_image, **mask_kw,
        )
        self.semantic = SemanticHead(self.backbone.stage_channels, num_classes + 1, skip=variant == "vkn-hole-skip") \
            if variant != "deconv" else None

    def last_layers(self) -> list[nn.Parameter]:
        """The output layers (box classifier and regressor, mask or class scores): trained with 10x lr."""
        mods: list[nn.Module] = [self.roi_heads.box_predictor]
        if self.roi_heads.mask_predictor is not None:
            mods.append(self.roi_heads.mask_predictor)
        if self.semantic is not None:
            mods += [b[-1] for b in self.semantic.vkn.branches]
            if self.semantic.skips is not None:
                mods.append(self.semantic.skips)
        return [p for m in mods for p in m.parameters()]

    def forward(self, images: list[torch.Tensor], targets: list[dict[str, torch.Tensor]] | None = None):
        original_sizes = [tuple(im.shape[-2:]) for im in images]
        batch, targets = self.transform(images, targets)
        stages = self.backbone(batch.tensors)
        neck = self.neck(stages[-1])
        features = OrderedDict([("0", neck)])
        proposals, rpn_losses = self.rpn(batch, features, targets)
        detections, det_losses = self.roi_heads(features, proposals, batch.image_sizes, targets)
        semantic = None
        if self.semantic is not None:
            semantic = self.semantic(neck, stages, tuple(batch.tensors.shape[-2:]))
        if self.training:
            losses = {**rpn_losses, **det_losses}
            if semantic is not None:
                losses["loss_semantic"] = F.cross_entropy(semantic, semantic_labels(targets, semantic.shape[-2:]), ignore_index=255)
            return losses
        if semantic is None:
            return self.transform.postprocess(detections, batch.image_sizes, original_sizes)
        out = []
        probs = semantic.softmax(1)
        for i, (det, im_s, o_s) in enumerate(zip(detections, batch.image_sizes, original_sizes)):
            p = F.interpolate(probs[i:i + 1, :, :im_s[0], :im_s[1]], size=o_s, mode="bilinear", align_corners=False)[0]
            boxes = resize_boxes(det["boxes"], im_s, o_s)
            out.append({**det, "boxes": boxes, "masks": box_masks(p, boxes, det["labels"])[:, None],
                        "semantic": p})
        return out


def semantic_labels(targets: list[dict[str, torch.Tensor]], size) -> torch.Tensor:
    """(B, H, W) long class map of a batch from the instances' masks (0 = background); the batch
    padding (beyond an image) is ignored (255)."""
    h, w = size
    out = torch.full((len(targets), h, w), 255, dtype=torch.long, device=targets[0]["labels"].device)
    for i, t in enumerate(targets):
        m = t["masks"]
        ih, iw = m.shape[-2:]
        lab = torch.zeros((ih, iw), dtype=torch.long, device=m.device)
        for k in range(len(t["labels"])):
            lab[m[k].bool()] = t["labels"][k]
        out[i, :ih, :iw] = lab
    return out


def box_masks(probs: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """(N, H, W) instance probabilities from (C, H, W) class probabilities: each detection's
    class probability inside its box, zero outside."""
    n = len(labels)
    h, w = probs.shape[-2:]
    out = torch.zeros((n, h, w), dtype=probs.dtype, device=probs.device)
    for k in range(n):
        x0, y0, x1, y1 = boxes[k].tolist()
        xa, ya = max(int(x0), 0), max(int(y0), 0)
        xb, yb = min(int(x1 + 0.999), w), min(int(y1 + 0.999), h)
        out[k, ya:yb, xa:xb] = probs[int(labels[k]), ya:yb, xa:xb]
    return out


def relu_init(module: nn.Module) -> None:
    """He initialisation of every (de)convolution in ``module``: PyTorch's default shrinks the
    signal through a deep ReLU stack trained from random weights, and the mask head then barely
    learns (its loss stayed at ln 2 for 150 iterations)."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
