"""Rigid object models: mesh in millimetres plus what travels with it (SPEC section 2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from finepose.errors import FineposeError
from finepose.models.symmetry import symmetry_transforms

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")
_MAX_TEXTURE_PX = 2048


@dataclass(eq=False)
class ObjectModel:
    """A rigid object: triangle mesh in mm, optional colours/texture, diameter, box and symmetries.

    Attributes:
        vertices: (V, 3) float32, mm, model frame.
        faces: (F, 3) int32 vertex indices.
        vertex_normals: (V, 3) float32 unit normals.
        vertex_colors: (V, 3) float32 in [0, 1], or None for an untextured CAD model.
        uv: (V, 2) float32 texture coordinates (origin bottom-left, OpenGL style), or None.
        texture: (H, W, 3) uint8 texture image (row 0 at the top), or None.
        diameter_mm: largest distance between two vertices.
        bbox_min, bbox_size: axis-aligned box in mm (BOP's ``min_x..`` and ``size_x..``).
        symmetries_discrete: list of 4x4 model-frame transforms (translation in mm) under which the
            object looks the same (BOP ``symmetries_discrete``).
        symmetries_continuous: list of ``{"axis": [3], "offset": [3] mm}`` (BOP ``symmetries_continuous``).
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    diameter_mm: float = 0.0
    bbox_min: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bbox_size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[dict[str, list[float]]] = field(default_factory=list)
    source: str = ""

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        where = self.source or self.name
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) == 0:
            raise FineposeError(f"{where}: mesh has no vertices")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise FineposeError(f"{where}: mesh has no triangles")
        if not np.isfinite(self.vertices).all():
            raise FineposeError(f"{where}: mesh has non-finite vertex coordinates")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise FineposeError(f"{where}: faces index vertices that do not exist")
        self.vertex_normals = np.ascontiguousarray(self.vertex_normals, dtype=np.float32)
        if self.diameter_mm <= 0:
            self.diameter_mm = mesh_diameter(self.hull_vertices)  # one qhull run serves the window too
        if not np.any(self.bbox_size):
            lo, hi = self.vertices.min(0), self.vertices.max(0)
            self.bbox_min, self.bbox_size = lo.astype(np.float64), (hi - lo).astype(np.float64)
        self.symmetries_discrete = [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in self.symmetries_discrete]

    @property
    def has_color(self) -> bool:
        return self.vertex_colors is not None or self.texture is not None

    @property
    def has_symmetry(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    @property
    def bbox_corners(self) -> np.ndarray:
        """The 8 corners (8, 3) of the axis-aligned bounding box, mm."""
        lo, size = np.asarray(self.bbox_min), np.asarray(self.bbox_size)
        idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
        return lo + idx * size

    def proxy(self, max_faces: int = 3000) -> "ObjectModel":
        """A lighter stand-in for rendering silhouettes many times: the mesh simplified by quadric
        edge collapse to about ``max_faces`` faces (colours and normals from the nearest original
        vertex), cached. Measured on the LM-O models: the outline moves by ~0.05 px on average
        for a 100 px object, and a silhouette renders 3x faster. Models already under
        ``max_faces`` are their own proxy."""
        cached = getattr(self, "_proxy", None)
        if cached is not None and cached[0] == max_faces:
            return cached[1]
        out = _decimated(self, max_faces) if len(self.faces) > max_faces else self
        self._proxy = (max_faces, out)
        return out

    @property
    def hull_vertices(self) -> np.ndarray:
        """The vertices (K, 3) float32 mm on the mesh's convex hull (every vertex of a flat or
        degenerate mesh), cached: a projection's extremes and nearest depth are always among them
        (a perspective view maps the hull onto the hull of the projected points), so a silhouette's
        window needs only these (a 3000-face proxy: ~200 of ~1700)."""
        cached = getattr(self, "_hull", None)
        if cached is None:
            cached = self._hull = self.vertices[hull_indices(self.vertices)]
        return cached

    def eval_points(self, max_points: int = 2000) -> np.ndarray:
        """Up to ``max_points`` vertices (float64, mm) spread over the mesh, for pose metrics."""
        v = self.vertices.astype(np.float64)
        if len(v) <= max_points:
            return v
        return v[np.linspace(0, len(v) - 1, max_points).astype(int)]

    def symmetry_transforms(self, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """All symmetry transforms as ``(Rs (S, 3, 3), ts (S, 3) mm)``, identity included; see
        :func:`finepose.models.symmetry.symmetry_transforms`."""
        return symmetry_transforms(self.symmetries_discrete, self.symmetries_continuous, max_sym_disc_step)

    def models_info(self) -> dict[str, Any]:
        """This model's BOP ``models_info.json`` entry."""
        info: dict[str, Any] = {"diameter": float(self.diameter_mm)}
        for i, ax in enumerate("xyz"):
            info[f"min_{ax}"] = float(self.bbox_min[i])
            info[f"size_{ax}"] = float(self.bbox_size[i])
        if self.symmetries_discrete:
            info["symmetries_discrete"] = [np.asarray(s).reshape(-1).tolist() for s in self.symmetries_discrete]
        if self.symmetries_continuous:
            info["symmetries_continuous"] = [
                {"axis": list(map(float, s["axis"])), "offset": list(map(float, s["offset"]))}
                for s in self.symmetries_continuous
            ]
        return info

    def __repr__(self) -> str:
        colour = "texture" if self.texture is not None else ("vertex colours" if self.vertex_colors is not None else "no colour")
        return (
            f"ObjectModel(id={self.obj_id}, name={self.name!r}, {len(self.vertices)} vertices, {len(self.faces)} faces, "
            f"diameter={self.diameter_mm:.1f} mm, {colour})"
        )


def hull_indices(vertices: np.ndarray) -> np.ndarray:
    """Indices of the points (N, 3) on their convex hull, sorted; all of them when the points are
    flat or degenerate (no 3D hull)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(vertices, dtype=np.float64)
    try:
        return np.sort(ConvexHull(pts).vertices)
    except (QhullError, ValueError):
        return np.arange(len(pts))


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance (mm) between two vertices, computed on the convex hull."""
    from scipy.spatial.distance import pdist

    pts = np.asarray(vertices, dtype=np.float64)
    pts = pts[hull_indices(pts)]
    if len(pts) > 4000:  # keep pdist's memory bounded
        pts = pts[np.linspace(0, len(pts) - 1, 4000).astype(int)]
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


def _texture_image(visual: Any) -> np.ndarray | None:
    mat = getattr(visual, "material", None)
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    if img is None:
        return None
    from PIL import Image

    img = img.convert("RGB")
    if max(img.size) > _MAX_TEXTURE_PX:
        s = _MAX_TEXTURE_PX / max(img.size)
        img = img.resize((max(1, round(img.size[0] * s)), max(1, round(img.size[1] * s))), Image.BILINEAR)
    return np.asarray(img, dtype=np.uint8)


def load_mesh(
    path: str | Path,
    obj_id: int = 1,
    name: str | None = None,
    scale: float = 1.0,
    info: dict[str, Any] | None = None,
) -> ObjectModel:
    """Read a PLY/OBJ/STL/GLB mesh into an :class:`ObjectModel`.

    Args:
        path: mesh file.
        obj_id: id to give the model.
        name: defaults to the file stem (or its folder's name for generic stems like ``textured``).
        scale: multiply coordinates by this to get millimetres (1000 for meshes in metres).
        info: a BOP ``models_info.json`` entry (mm) supplying diameter, box and symmetries.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FineposeError(f"{path}: no such mesh file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise FineposeError(f"{path}: unsupported mesh format {path.suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    if not np.isfinite(scale) or scale <= 0:
        raise FineposeError(f"--scale must be a positive number, got {scale}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds of errors for broken files
        raise FineposeError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise FineposeError(f"{path}: mesh is empty (no triangles)")

    vertices = np.asarray(mesh.vertices, dtype=np.float64) * scale
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    colors = uv = texture = None
    visual = mesh.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None:
        texture = _texture_image(visual)
        if texture is not None and len(visual.uv) == len(vertices):
            uv = np.asarray(visual.uv, dtype=np.float32)
        else:
            texture = None
    elif visual.kind == "vertex":
        vc = np.asarray(visual.vertex_colors)
        if len(vc) == len(vertices):
            colors = vc[:, :3].astype(np.float32) / 255.0
    elif visual.kind == "face":
        fc = np.asarray(visual.face_colors)[:, :3].astype(np.float32) / 255.0
        # Spread face colours to vertices (mean of incident faces): the renderer interpolates.
        acc = np.zeros((len(vertices), 3))
        cnt = np.zeros(len(vertices))
        np.add.at(acc, mesh.faces.reshape(-1), np.repeat(fc, 3, axis=0))
        np.add.at(cnt, mesh.faces.reshape(-1), 1)
        colors = (acc / np.maximum(cnt, 1)[:, None]).astype(np.float32)

    if name is None:
        name = path.stem
        if name.startswith(("textured", "model", "mesh", "google")):
            name = path.parent.name
    kw: dict[str, Any] = {}
    if info:
        kw = models_info_fields(info)
    return ObjectModel(
        obj_id=int(obj_id), name=name, vertices=vertices, faces=np.asarray(mesh.faces), vertex_normals=normals,
        vertex_colors=colors, uv=uv, texture=texture, source=str(path), **kw,
    )


def models_info_fields(info: dict[str, Any]) -> dict[str, Any]:
    """:class:`ObjectModel` keyword arguments from a BOP ``models_info.json`` entry."""
    kw: dict[str, Any] = {}
    if "diameter" in info:
        kw["diameter_mm"] = float(info["diameter"])
    if all(f"min_{a}" in info and f"size_{a}" in info for a in "xyz"):
        kw["bbox_min"] = np.array([info[f"min_{a}"] for a in "xyz"], dtype=np.float64)
        kw["bbox_size"] = np.array([info[f"size_{a}"] for a in "xyz"], dtype=np.float64)
    kw["symmetries_discrete"] = [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in info.get("symmetries_discrete", [])]
    kw["symmetries_continuous"] = [dict(axis=list(s["axis"]), offset=list(s["offset"])) for s in info.get("symmetries_continuous", [])]
    return kw


def _decimated(model: ObjectModel, max_faces: int) -> ObjectModel:
    """The mesh simplified by quadric edge collapse (fast-simplification) to about ``max_faces``
    faces; each new vertex takes the colour and normal of its nearest original vertex."""
    import fast_simplification
    from scipy.spatial import cKDTree

    v0 = np.ascontiguousarray(model.vertices, dtype=np.float32)
    reduction = 1.0 - max_faces / len(model.faces)
    v, f = fast_simplification.simplify(v0, np.ascontiguousarray(model.faces, dtype=np.int32), target_reduction=reduction)
    if len(f) == 0:
        return model
    near = cKDTree(v0).query(v)[1]
    colors = model.vertex_colors[near] if model.vertex_colors is not None else None
    return ObjectModel(
        obj_id=model.obj_id, name=model.name, vertices=v.astype(np.float64), faces=f.astype(np.int64),
        vertex_normals=np.asarray(model.vertex_normals, dtype=np.float64)[near], vertex_colors=colors,
        diameter_mm=model.diameter_mm, bbox_min=model.bbox_min, bbox_size=model.bbox_size,
        symmetries_discrete=model.symmetries_discrete, symmetries_continuous=model.symmetries_continuous,
        source=model.source,
    )
