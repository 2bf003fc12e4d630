"""Loading sets of models: a BOP ``models/`` folder, a folder of meshes, or one mesh file; URDF
files (articulated objects) wherever a mesh may be."""

from __future__ import annotations

import json
from pathlib import Path

from finepose.errors import FineposeError
from finepose.models.object_model import MESH_SUFFIXES, ObjectModel, load_mesh


def _find_mesh(folder: Path) -> Path | None:
    """The folder's URDF if it has one (the meshes beside it are its links), else its first mesh."""
    urdfs = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".urdf")
    if urdfs:
        return urdfs[0]
    meshes = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    return meshes[0] if meshes else None


def _load_any(path: Path, obj_id: int, name: str | None, scale: float, info=None):
    if path.suffix.lower() == ".urdf":
        from finepose.models.articulated import load_urdf

        m = load_urdf(path, obj_id=obj_id)  # URDF lengths are metres
        if name:
            m.name = name
        return m
    return load_mesh(path, obj_id=obj_id, name=name, scale=scale, info=info)


def load_models(path: str | Path, scale: float = 1.0, obj_ids: list[int] | None = None) -> dict[int, ObjectModel]:
    """Load every model under ``path``, keyed by object id (ascending).

    ``path`` may be:
      * a BOP models folder (has ``models_info.json``; meshes ``obj_{id:06d}.ply``, in mm): ids,
        diameters, boxes and symmetries come from the JSON;
      * a folder of mesh files, or of sub-folders holding one mesh each (YCB layout): ids 1..N in
        sorted name order, names from the file stems or sub-folder names;
      * a single mesh file (id 1).

    ``scale`` converts coordinates to mm (1000 for meshes in metres); ``obj_ids`` keeps only those.
    """
    path = Path(path)
    if not path.exists():
        raise FineposeError(f"{path}: no such model file or folder")
    if path.is_file():
        models = {1: _load_any(path, 1, None, scale)}
    elif (path / "models_info.json").is_file():
        models = _load_bop_models(path, scale, obj_ids)
    else:
        entries: list[tuple[str, Path]] = []
        for p in sorted(path.iterdir()):
            if p.is_file() and (p.suffix.lower() in MESH_SUFFIXES or p.suffix.lower() == ".urdf"):
                entries.append((p.stem, p))
            elif p.is_dir() and (m := _find_mesh(p)) is not None:
                entries.append((p.name, m))
        if not entries:
            raise FineposeError(f"{path}: no mesh files ({', '.join(MESH_SUFFIXES)}) and no models_info.json")
        models = {}
        for i, (name, mesh_path) in enumerate(entries, start=1):
            if obj_ids is None or i in obj_ids:
                models[i] = _load_any(mesh_path, i, name, scale)
    if obj_ids is not None:
        missing = sorted(set(obj_ids) - set(models))
        if missing:
            raise FineposeError(f"{path}: no model with id {', '.join(map(str, missing))}")
    return dict(sorted(models.items()))


def load_model(path: str | Path, scale: float = 1.0, obj_id: int | None = None) -> ObjectModel:
    """One model: a mesh file, or the model ``obj_id`` of a models folder (which may be left out
    when the folder holds a single model)."""
    path = Path(path)
    if path.is_dir():
        models = load_models(path, scale=scale, obj_ids=[obj_id] if obj_id is not None else None)
        if obj_id is None and len(models) > 1:
            raise FineposeError(f"{path}: holds {len(models)} models; pick one with --obj-id")
        return next(iter(models.values()))
    return _load_any(path, obj_id if obj_id is not None else 1, None, scale)


def _load_bop_models(folder: Path, scale: float, obj_ids: list[int] | None) -> dict[int, ObjectModel]:
    info_path = folder / "models_info.json"
    try:
        infos = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FineposeError(f"{info_path}: cannot read ({exc})") from None
    models: dict[int, ObjectModel] = {}
    for key, info in infos.items():
        obj_id = int(key)
        if obj_ids is not None and obj_id not in obj_ids:
            continue
        if "urdf" in info:  # an articulated object: its URDF and link meshes in a sub-folder
            from finepose.models.articulated import load_urdf

            urdf = folder / info["urdf"]
            models[obj_id] = load_urdf(urdf, obj_id=obj_id)
            continue
        mesh_path = folder / f"obj_{obj_id:06d}.ply"
        if not mesh_path.is_file():
            raise FineposeError(f"{mesh_path}: listed in models_info.json but missing")
        # BOP models_info is in mm; a scale other than 1 applies to the mesh only if asked.
        if scale != 1.0:
            info = dict(info)
            info.pop("diameter", None)
            for a in "xyz":
                info.pop(f"min_{a}", None)
                info.pop(f"size_{a}", None)
        models[obj_id] = load_mesh(mesh_path, obj_id=obj_id, name=f"obj_{obj_id:06d}", scale=scale, info=info)
    return models


def save_bop_models(models: dict[int, ObjectModel], folder: str | Path) -> None:
    """Write models the BOP way: ``obj_{id:06d}.ply`` in mm (with normals and vertex colours) and
    ``models_info.json``."""
    import numpy as np
    import trimesh

    import shutil

    from finepose.models.articulated import ArticulatedModel

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    infos = {}
    for obj_id, m in sorted(models.items()):
        if isinstance(m, ArticulatedModel):
            # The URDF with its meshes, as they are, in obj_{id}/; models_info points at it.
            src = Path(m.source)
            sub = folder / f"obj_{obj_id:06d}"
            shutil.copytree(src.parent, sub, dirs_exist_ok=True)
            infos[str(obj_id)] = {"urdf": f"{sub.name}/{src.name}", "diameter": m.diameter_mm, "joints": m.joint_names}
            continue
        colors = None
        if m.vertex_colors is not None:
            colors = np.column_stack([np.clip(m.vertex_colors * 255, 0, 255), np.full(len(m.vertices), 255)]).astype(np.uint8)
        elif m.texture is not None and m.uv is not None:
            colors = _sample_texture_colors(m)
        mesh = trimesh.Trimesh(m.vertices, m.faces, vertex_normals=m.vertex_normals, vertex_colors=colors, process=False)
        mesh.export(folder / f"obj_{obj_id:06d}.ply", encoding="binary")
        infos[str(obj_id)] = m.models_info()
    (folder / "models_info.json").write_text(json.dumps(infos, indent=2))


def _sample_texture_colors(m: ObjectModel):
    import numpy as np

    h, w = m.texture.shape[:2]
    u = np.clip((m.uv[:, 0] % 1.0) * (w - 1), 0, w - 1).round().astype(int)
    v = np.clip((1.0 - m.uv[:, 1] % 1.0) * (h - 1), 0, h - 1).round().astype(int)
    rgb = m.texture[v, u]
    return np.column_stack([rgb, np.full(len(rgb), 255)]).astype(np.uint8)
