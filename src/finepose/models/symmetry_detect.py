"""Symmetries of a mesh found from its geometry, in BOP's form (``symmetries_discrete`` 4x4 and
``symmetries_continuous`` axis + offset), for models whose ``models_info.json`` has none.

Candidate axes are the principal axes of the surface (through its centre of area); a rotation is a
symmetry when it maps an even sampling of the surface onto the surface: the 95th percentile of the
distance from each moved sample to the nearest original one stays below ``tol_frac`` x diameter.
A continuous symmetry is a rotation axis that passes that test at every tested angle; discrete ones
are half, third and quarter turns about the axes. Geometry only: colours and textures are ignored
(as they are for texture-less CAD models).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from finepose.models.object_model import ObjectModel


@dataclass
class SymmetryReport:
    continuous: list[dict[str, list[float]]]
    discrete: list[np.ndarray]
    errors: dict[str, float]  # per tested candidate: p95 distance / diameter


def _surface_samples(model: ObjectModel, n: int, seed: int) -> np.ndarray:
    import trimesh

    mesh = trimesh.Trimesh(model.vertices.astype(np.float64), model.faces, process=False)
    pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    if len(pts) < n // 2:
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def _error(tree: cKDTree, pts: np.ndarray, R: np.ndarray, c: np.ndarray, diameter: float) -> float:
    moved = (pts - c) @ R.T + c
    d, _ = tree.query(moved, k=1)
    return float(np.percentile(d, 95) / diameter)


def detect_symmetries(model: ObjectModel, tol_frac: float = 0.025, n_samples: int = 6000, seed: int = 0) -> SymmetryReport:
    """Find the symmetries of ``model`` (see the module doc)."""
    pts = _surface_samples(model, n_samples, seed)
    # Reference set: denser, so that the nearest-point distance measures shape, not sampling.
    ref = _surface_samples(model, 3 * n_samples, seed + 1)
    tree = cKDTree(ref)
    c = pts.mean(axis=0)
    cov = np.cov((pts - c).T)
    _, vecs = np.linalg.eigh(cov)
    axes = [vecs[:, i] / np.linalg.norm(vecs[:, i]) for i in range(3)]
    diam = model.diameter_mm
    errors: dict[str, float] = {}
    continuous = []
    cont_axes = []
    for i, a in enumerate(axes):
        errs = [_error(tree, pts, Rotation.from_rotvec(a * np.radians(ang)).as_matrix(), c, diam) for ang in (20, 45, 90, 135, 180, 250)]
        errors[f"continuous axis {i}"] = max(errs)
        if max(errs) <= tol_frac:
            continuous.append({"axis": [float(x) for x in np.round(a, 6)], "offset": [float(x) for x in np.round(c, 4)]})
            cont_axes.append(a)
    if len(continuous) > 1:  # a sphere-like shape: keep one axis (BOP has no "spherical" entry)
        continuous = continuous[:1]
        cont_axes = cont_axes[:1]
    discrete = []
    for i, a in enumerate(axes):
        for k in (4, 3, 2):
            if any(abs(np.dot(a, ca)) > 0.99 for ca in cont_axes):
                continue  # subsumed by the continuous symmetry about the same axis
            R = Rotation.from_rotvec(a * 2 * np.pi / k).as_matrix()
            e = _error(tree, pts, R, c, diam)
            errors[f"{k}-fold about axis {i}"] = e
            if e <= tol_frac:
                if cont_axes and discrete:
                    break  # with a continuous axis, one flip across it generates the others
                for j in range(1, k):
                    Rj = Rotation.from_rotvec(a * 2 * np.pi * j / k).as_matrix()
                    T = np.eye(4)
                    T[:3, :3] = Rj
                    T[:3, 3] = c - Rj @ c
                    discrete.append(np.round(T, 6))
                break  # the highest order that fits; its turns are all listed
    return SymmetryReport(continuous=continuous, discrete=discrete, errors=errors)


def with_detected_symmetries(model: ObjectModel, tol_frac: float = 0.025) -> ObjectModel:
    """``model`` itself if it lists symmetries, else a copy carrying those :func:`detect_symmetries`
    finds (none found: a copy without any)."""
    import dataclasses

    if model.has_symmetry:
        return model
    rep = detect_symmetries(model, tol_frac=tol_frac)
    return dataclasses.replace(model, symmetries_discrete=rep.discrete, symmetries_continuous=rep.continuous)
