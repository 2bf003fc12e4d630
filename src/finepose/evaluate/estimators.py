"""Estimators for ``finepose eval``: one small interface, registered by name.

An estimator gets, per image, what its tier allows (SPEC section 7):

* ``refine``: per target the image, camera, model, true ``bbox_visib``, an initial pose perturbed from
  the truth and, with ``--oracle-mask``, the true visible mask;
* ``box``: per target the same without the initial pose;
* ``full``: the image and the object models alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.models.object_model import ObjectModel

TIERS = ("refine", "box", "full")


def coerce_option(name: str, value: Any, default: Any, annotation: Any = "") -> Any:
    """``value`` of option ``name`` (as given on the command line: a string, or what JSON made of it)
    in the type of its ``default``: ``"a,b"`` or a list for tuples, ``none`` for None where the
    ``annotation`` allows it (else an empty tuple), ``true``/``false`` for booleans. String options
    keep their text."""
    text = value.strip().lower() if isinstance(value, str) else None
    if isinstance(default, str) and isinstance(value, str):
        return value  # "none" is a value of its own for some (features=none)
    if value is None or text == "none":
        if "None" in str(annotation) or default is None:
            return None
        if isinstance(default, tuple):
            return ()
        raise FineposeError(f"option {name} cannot be none")
    if default is None and str(annotation).startswith("bool"):
        default = False  # "bool | None": a boolean when given
    try:
        if isinstance(default, bool):
            if isinstance(value, bool):
                return value
            if text in ("1", "true", "yes"):
                return True
            if text in ("0", "false", "no"):
                return False
            raise ValueError
        if isinstance(default, tuple):
            items = value.split(",") if isinstance(value, str) else list(value) if isinstance(value, (list, tuple)) else [value]
            items = [x.strip() if isinstance(x, str) else x for x in items]
            items = [x for x in items if x not in ("", "none")]
            numeric = all(isinstance(x, (int, float)) or str(x).replace(".", "", 1).lstrip("-").isdigit() for x in items)
            return tuple(float(x) for x in items) if numeric and items else tuple(str(x) for x in items)
        if default is None:
            return value
        return type(default)(value)
    except (TypeError, ValueError):
        raise FineposeError(f"option {name}: cannot read {value!r} as {type(default).__name__}") from None


@dataclass
class TargetInput:
    """What an estimator gets for one target of the ``refine`` and ``box`` tiers."""

    obj_id: int
    model: ObjectModel
    box: tuple[float, float, float, float] | None
    init_pose: Pose | None = None
    mask: np.ndarray | None = None
    init_joints: dict[str, float] | None = None  # articulated objects, refine tier
    occluders: np.ndarray | None = None  # with the oracle mask: the other objects' visible masks


class Estimator:
    """Base class. Subclasses set ``name`` and ``tiers`` and implement what their tiers need.

    One instance lives in each worker process and is reused for every image it is given."""

    name: ClassVar[str] = ""
    tiers: ClassVar[tuple[str, ...]] = ()
    has_coarse: ClassVar[bool] = False
    #: Takes a ``processes`` option for the full tier: that many processes on each image.
    processes_per_image: ClassVar[bool] = False
    #: Uses a known table plane in the full tier (``estimate_image(table=)``, ``--oracle-table``).
    takes_table: ClassVar[bool] = False

    def __init__(self, models: Mapping[int, ObjectModel], **options: Any):
        self.models = dict(models)
        if options:
            raise FineposeError(f"estimator {self.name!r} takes no options, got {', '.join(options)}")

    def estimate_target(self, image: np.ndarray, camera: Camera, target: TargetInput) -> Estimate:
        """One object of the ``refine`` or ``box`` tier."""
        raise FineposeError(f"estimator {self.name!r} does not support per-target tiers")

    def estimate_image(self, image: np.ndarray, camera: Camera, table: Any = None) -> list[Estimate]:
        """Every object found in the image (``full`` tier); ``table``: the plane the objects rest on
        (a :class:`~finepose.coarse.plane.SupportPlane`), for estimators that take one."""
        raise FineposeError(f"estimator {self.name!r} does not support the full tier")


_REGISTRY: dict[str, type[Estimator]] = {}


def register_estimator(cls: type[Estimator]) -> type[Estimator]:
    if not cls.name or not cls.tiers:
        raise TypeError("an estimator needs a name and its tiers")
    _REGISTRY[cls.name] = cls
    return cls


def estimator_names() -> list[str]:
    _load_plugins()
    return sorted(_REGISTRY)


def get_estimator_class(name: str) -> type[Estimator]:
    _load_plugins()
    if name not in _REGISTRY:
        raise FineposeError(f"--estimator: unknown estimator {name!r} (known: {', '.join(sorted(_REGISTRY))})")
    return _REGISTRY[name]


_PLUGIN_MODULES: list[str] = ["finepose.fine.estimator", "finepose.coarse.estimator"]  # stage packages that register estimators on import


def _load_plugins() -> None:
    import importlib

    for mod in _PLUGIN_MODULES:
        importlib.import_module(mod)


@register_estimator
class InitEstimator(Estimator):
    """Returns the refine tier's initial pose unchanged: the starting error of that tier."""

    name = "init"
    tiers = ("refine",)

    def estimate_target(self, image: np.ndarray, camera: Camera, target: TargetInput) -> Estimate:
        return Estimate(obj_id=target.obj_id, pose=target.init_pose, score=1.0, box=target.box)

