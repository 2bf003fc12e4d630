"""How a rigid object can rest on a plane: its stable resting poses (trimesh's quasi-static
analysis of the convex hull about the centre of mass), for the tabletop scenes ``finepose synth``
makes and for the support-plane prior of the coarse stage (:mod:`finepose.coarse.plane`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from finepose.models.object_model import ObjectModel


@dataclass
class RestingPoses:
    """Resting poses of a model, most probable first.

    Attributes:
        transforms: (n, 4, 4) model -> resting frame, the lowest point on z = 0 (+z up).
        probs: (n,) their probabilities (summing to 1).
        footprints: per pose, the (k, 2) hull of the model's xy in the resting frame, mm.
    """

    transforms: np.ndarray
    probs: np.ndarray
    footprints: list[np.ndarray] = field(default_factory=list)

    @property
    def up_directions(self) -> np.ndarray:
        """(n, 3) unit vectors in the model frame that point up (away from the plane) in each pose."""
        return np.ascontiguousarray(self.transforms[:, 2, :3])


def resting_poses(model: ObjectModel, max_poses: int = 6, upright: bool = False, footprints: bool = True) -> RestingPoses:
    """The model's ``max_poses`` most probable resting poses on a plane, with their footprints
    (unless ``footprints`` is False: an empty list); with ``upright`` the one pose standing on the
    model's own z axis (as LM-O's objects stand). Degenerate hulls (flat meshes) rest on the
    model's own XY plane."""
    import trimesh
    from scipy.spatial import ConvexHull

    if upright:
        T, p = np.eye(4)[None], np.ones(1)
        T[0, 2, 3] = -float(model.vertices[:, 2].min())
        max_poses = 1
    else:
        mesh = trimesh.Trimesh(model.vertices.astype(np.float64), model.faces, process=False)
        try:
            # Resting poses depend only on the hull and the centre of mass: the hull is much faster.
            com = mesh.center_mass if mesh.is_watertight else mesh.centroid
            T, p = trimesh.poses.compute_stable_poses(mesh.convex_hull, center_mass=com, n_samples=1)
        except Exception:
            T, p = np.eye(4)[None], np.ones(1)
    if len(T) == 0:
        T, p = np.eye(4)[None], np.ones(1)
    order = np.argsort(-p)[:max_poses]
    T, p = T[order], p[order] / p[order].sum()
    foot = []
    for Ti in T if footprints else ():
        v = model.vertices.astype(np.float64) @ Ti[:3, :3].T + Ti[:3, 3]
        xy = v[:, :2]
        try:
            foot.append(xy[ConvexHull(xy).vertices])
        except Exception:
            foot.append(np.array([xy.min(0), [xy.max(0)[0], xy.min(0)[1]], xy.max(0), [xy.min(0)[0], xy.max(0)[1]]]))
    return RestingPoses(T, p, foot)
