"""A known table (beyond the thesis): the objects of a tabletop scene rest on one plane, each in
one of its stable resting poses (:mod:`finepose.models.resting`). Where the table's plane is known
(a calibrated work cell, a marker on the table), it tells each coarse hypothesis how far it is
from resting on it — tilted away from every resting pose, or at a depth (and so a size) that
floats above or sinks into the table — which separates objects of one shape but different sizes
(a cracker box from a gelatin box) and views that the exemplars' silhouettes confuse.

Conventions: camera frame, mm. A plane is its unit ``normal`` pointing up (from the table to the
side the camera is on) and ``offset_mm``: points X on it have ``normal @ X == offset_mm`` (< 0:
the camera, at the origin, is above it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from finepose.errors import FineposeError
from finepose.geometry.pose import Pose
from finepose.models.object_model import ObjectModel


@dataclass(frozen=True)
class SupportPlane:
    """The plane the scene's objects rest on, in the camera frame: ``normal`` (3,) unit, pointing
    up; ``offset_mm`` (negative: the camera is above the plane)."""

    normal: np.ndarray
    offset_mm: float

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, np.float64).reshape(-1)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-9:
            raise FineposeError(f"a table plane's normal must be 3 finite numbers, not all 0, got {self.normal!r}")
        if not np.isfinite(self.offset_mm) or self.offset_mm >= 0:
            raise FineposeError(f"the camera must be above the table plane (offset_mm < 0 with the normal up), got offset_mm {self.offset_mm}")
        object.__setattr__(self, "normal", n / np.linalg.norm(n))
        object.__setattr__(self, "offset_mm", float(self.offset_mm))

    @classmethod
    def from_world(cls, R_w2c: np.ndarray, t_w2c: np.ndarray) -> "SupportPlane":
        """The plane z = 0 of a world frame with +z up (BOP's ``cam_R_w2c``, ``cam_t_w2c``: world
        to camera, mm), e.g. a table's frame."""
        R = np.asarray(R_w2c, np.float64).reshape(3, 3)
        n = R[:, 2]
        return cls(n, float(n @ np.asarray(t_w2c, np.float64).reshape(3)))

    @classmethod
    def from_dict(cls, d: Mapping, what: str = "table") -> "SupportPlane":
        """From ``{"normal": [3], "offset_mm": x}`` (camera frame) or ``{"cam_R_w2c": [9],
        "cam_t_w2c": [3]}`` (the world's z = 0 plane, +z up); a one-line error naming ``what``
        for anything else."""
        try:
            if "normal" in d:
                return cls(np.asarray(d["normal"], np.float64), float(d["offset_mm"]))
            if "cam_R_w2c" in d:
                return cls.from_world(np.asarray(d["cam_R_w2c"], np.float64), np.asarray(d["cam_t_w2c"], np.float64))
        except FineposeError as exc:
            raise FineposeError(f"{what}: {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise FineposeError(f"{what}: not a table plane ({type(exc).__name__}: {exc})") from None
        raise FineposeError(f"{what}: a table plane needs normal and offset_mm (camera frame) or cam_R_w2c and cam_t_w2c")

    def to_dict(self) -> dict:
        return {"normal": self.normal.tolist(), "offset_mm": self.offset_mm}


@dataclass(frozen=True)
class RestingShape:
    """What the plane needs of a model: the up directions (k, 3) of its resting poses in the model
    frame and its convex hull's vertices (m, 3) mm (the lowest point along any direction is one)."""

    ups: np.ndarray
    hull_mm: np.ndarray


def resting_shape(model: ObjectModel, max_poses: int = 12) -> RestingShape:
    """The model's :class:`RestingShape` from its ``max_poses`` most probable resting poses, cached
    on the model."""
    from finepose.models.resting import resting_poses

    cached = getattr(model, "_resting_shape", None)
    if cached is None or cached[0] != max_poses:
        shape = RestingShape(resting_poses(model, max_poses, footprints=False).up_directions, model.hull_vertices.astype(np.float64))
        cached = model._resting_shape = (max_poses, shape)
    return cached[1]


def plane_misfit(plane: SupportPlane, shape: RestingShape, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far poses (R (N, 3, 3), t (N, 3) mm) of one object are from resting on ``plane``: the
    |log| of the factor by which t must be scaled along its ray for the object's lowest point to
    touch the plane (5 where no positive factor does), the angle (deg) from the plane's normal,
    in the model frame, to the nearest up direction of a resting pose, and that factor (NaN where
    none is positive). All (N,)."""
    w = np.einsum("nji,j->ni", np.asarray(R, np.float64), plane.normal)  # the normal in each model frame
    low = (w @ shape.hull_mm.T).min(axis=1)  # the lowest point's height along it
    along = np.asarray(t, np.float64) @ plane.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = (plane.offset_mm - low) / along
    ok = np.isfinite(scale) & (scale > 1e-3)
    depth = np.where(ok, np.abs(np.log(np.where(ok, scale, 1.0))), 5.0)
    tilt = np.degrees(np.arccos(np.clip(w @ shape.ups.T, -1.0, 1.0))).min(axis=1)
    return depth, tilt, np.where(ok, scale, np.nan)


def plane_penalty(plane: SupportPlane, shape: RestingShape, R: np.ndarray, t: np.ndarray,
                  depth_weight: float = 20.0, tilt_weight: float = 0.1) -> np.ndarray:
    """``depth_weight`` x the depth misfit plus ``tilt_weight`` x the tilt (per deg) of poses
    (R (N, 3, 3), t (N, 3)) of one object on ``plane`` (:func:`plane_misfit`), (N,): what the
    table takes off their coarse scores."""
    depth, tilt, _ = plane_misfit(plane, shape, R, t)
    return depth_weight * depth + tilt_weight * tilt


def rest_on(plane: SupportPlane, shape: RestingShape, pose: Pose) -> Pose:
    """``pose`` set down on ``plane`` in the nearest of the object's resting poses: turned about
    the model origin by the least rotation that brings that pose's up direction onto the plane's
    normal, then moved along its ray until the lowest point touches the plane (``pose`` itself
    where no forward move does)."""
    from scipy.spatial.transform import Rotation

    up = pose.R @ shape.ups[int(np.argmax(shape.ups @ (pose.R.T @ plane.normal)))]
    axis = np.cross(up, plane.normal)
    s = np.linalg.norm(axis)
    turn = np.eye(3) if s < 1e-12 else Rotation.from_rotvec(axis / s * np.arctan2(s, float(up @ plane.normal))).as_matrix()
    R = turn @ pose.R
    _, _, scale = plane_misfit(plane, shape, R[None], pose.t[None])
    return Pose(R, pose.t * scale[0]) if np.isfinite(scale[0]) else pose


def table_of_poses(shapes: Sequence[RestingShape], poses: Sequence[Pose], max_angle_deg: float = 8.0,
                   max_offset_frac: float = 0.05) -> SupportPlane | None:
    """The plane that most of the objects at ``poses`` (with their ``shapes``) rest on, each in one
    of its resting poses — e.g. a scene's table from its annotated poses where the data carry no
    table pose: of the planes every object's resting poses stand on (the camera above), the one
    that the most other objects share (normals within ``max_angle_deg``, offsets within
    ``max_offset_frac``), its normal and offset averaged over them; None where no two agree."""
    planes = []
    for i, (shape, pose) in enumerate(zip(shapes, poses)):
        n = shape.ups @ pose.R.T
        d = (shape.hull_mm @ shape.ups.T).min(axis=0) + n @ pose.t
        planes += [(i, n[k], float(d[k])) for k in range(len(d)) if d[k] < 0]
    cos = np.cos(np.radians(max_angle_deg))
    best: dict = {}
    for _, n, d in planes:
        agree: dict = {}
        for j, n2, d2 in planes:
            if j not in agree and n @ n2 > cos and abs(d2 / d - 1) < max_offset_frac:
                agree[j] = (n2, d2)
        if len(agree) > len(best):
            best = agree
    if len(best) < 2:
        return None
    normal = np.mean([v[0] for v in best.values()], axis=0)
    return SupportPlane(normal, float(np.median([v[1] for v in best.values()])))
