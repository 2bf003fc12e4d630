"""Fully connected CRF (Krähenbühl and Koltun, via pydensecrf2) on upsampled label probabilities,
as the thesis's post-processing: a smoothness kernel (Gaussian in position) and an appearance
kernel (bilateral in position and colour)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from finepose.errors import FineposeError


@dataclass(frozen=True)
class CrfParams:
    """Dense-CRF settings. Widths in pixels (``*_sxy``) and colour levels (``bilateral_srgb``);
    weights are the Potts compatibilities. Defaults: smoothness weight 3, width 3 (thesis); the
    appearance kernel's by ``finepose crf-tune``."""

    smooth_weight: float = 3.0
    smooth_sxy: float = 3.0
    appearance_weight: float = 5.0
    appearance_sxy: float = 50.0
    appearance_srgb: float = 10.0
    iterations: int = 5

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CrfParams":
        try:
            return cls(**d)
        except TypeError as e:
            raise FineposeError(f"bad CRF parameters {d}: {e}") from None


def dense_crf(image: np.ndarray, probs: np.ndarray, params: CrfParams = CrfParams()) -> np.ndarray:
    """Marginals (L, H, W) float32 after mean-field inference.

    Args:
        image: (H, W, 3) uint8 RGB.
        probs: (L, H, W) label probabilities (they need not sum to one; they are normalised).
    """
    import pydensecrf.densecrf as dcrf

    if probs.ndim != 3 or probs.shape[1:] != image.shape[:2]:
        raise FineposeError(f"CRF: probabilities {probs.shape} do not match the image {image.shape[:2]}")
    n, h, w = probs.shape
    p = np.clip(probs.astype(np.float32), 1e-6, None)
    p /= p.sum(0, keepdims=True)
    crf = dcrf.DenseCRF2D(w, h, n)
    crf.setUnaryEnergy(np.ascontiguousarray(-np.log(p).reshape(n, -1)))
    crf.addPairwiseGaussian(sxy=params.smooth_sxy, compat=params.smooth_weight)
    crf.addPairwiseBilateral(sxy=params.appearance_sxy, srgb=params.appearance_srgb,
                             rgbim=np.ascontiguousarray(image, dtype=np.uint8), compat=params.appearance_weight)
    q = crf.inference(int(params.iterations))
    return np.asarray(q, np.float32).reshape(n, h, w)


def crf_grid(weights=(3.0, 5.0, 10.0), sxys=(30.0, 50.0, 80.0), srgbs=(3.0, 5.0, 10.0, 13.0),
             base: CrfParams = CrfParams()) -> list[CrfParams]:
    """The appearance-kernel settings that ``crf-tune`` tries (DeepLab's search ranges)."""
    return [CrfParams(base.smooth_weight, base.smooth_sxy, w, s, r, base.iterations) for w in weights for s in sxys for r in srgbs]
