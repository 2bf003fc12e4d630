"""The ``fine`` estimator of ``finepose eval`` (refine tier)."""

from __future__ import annotations

import inspect

from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.evaluate.estimators import Estimator, TargetInput, coerce_option, register_estimator


def _refine_options() -> dict[str, inspect.Parameter]:
    from finepose.fine.refine import refine

    skip = {"image", "camera", "model", "init_pose", "mask", "box", "occluders", "renderer", "init_joints"}
    return {k: p for k, p in inspect.signature(refine).parameters.items() if k not in skip}


@register_estimator
class FineEstimator(Estimator):
    """Fine alignment from the refine tier's initial pose. Every keyword of
    :func:`finepose.fine.refine` is an option (``--option features=chamfer --option hypotheses=false``)."""

    name = "fine"
    tiers = ("refine",)

    def __init__(self, models, **options):
        allowed = _refine_options()
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise FineposeError(f"estimator 'fine': unknown option {', '.join(unknown)} (known: {', '.join(allowed)})")
        from finepose.fine.ensemble import FEATURES

        if options.get("features", "ensemble") not in FEATURES + ("none",):
            raise FineposeError(f"--option features must be one of {', '.join(FEATURES + ('none',))}, got {options['features']!r}")
        self.options = {k: coerce_option(k, v, allowed[k].default, allowed[k].annotation) for k, v in options.items()}
        super().__init__(models)

    def estimate_target(self, image, camera, target: TargetInput) -> Estimate:
        from finepose.fine.refine import refine

        return refine(image, camera, target.model, target.init_pose, mask=target.mask, box=target.box,
                      occluders=target.occluders, init_joints=target.init_joints, **self.options)
