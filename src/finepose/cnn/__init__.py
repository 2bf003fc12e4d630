"""CNN region proposals (thesis chapter 4, SPEC §4): Faster R-CNN with a deconvolution mask head
(``deconv``), the variable-kernel network with atrous convolutions (``vkn-hole``) and its skip
architecture (``vkn-hole-skip``), dense-CRF post-processing, training and evaluation.

Needs the ``cnn`` extra (torch, torchvision, pydensecrf2); importing this package does not import
torch until a network is built or loaded."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from finepose.cnn.crf import CrfParams, dense_crf
from finepose.cnn.infer import Instance, Segmenter, draw_instances
from finepose.errors import FineposeError

SHIPPED_WEIGHTS = "lmo_deconv_resnet18.pt"

__all__ = ["CrfParams", "Instance", "Segmenter", "dense_crf", "draw_instances", "shipped_weights"]


def shipped_weights() -> Path:
    """The network shipped with the package: ``deconv`` / ``resnet18`` for the 8 LM-O objects,
    trained on synthetic scenes (see ``weights/TRAINING.md`` beside it)."""
    p = Path(str(resources.files("finepose.cnn") / "weights" / SHIPPED_WEIGHTS))
    if not p.is_file():
        raise FineposeError(f"{p}: the shipped CNN weights are missing from this installation; pass --weights")
    return p
