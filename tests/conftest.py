"""Shared fixtures: the real data in ../shared/data, a renderer, and small analytic meshes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from finepose.geometry import Camera, Pose
from finepose.models import ObjectModel

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FINEPOSE_SHARED", REPO.parent / "shared"))
LMO = SHARED / "data" / "lmo"
YCB = SHARED / "data" / "ycb"


def _need(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CI"):  # CI always has shared/ beside the clone: missing data is a failure there
            pytest.fail(f"real data not found at {path}")
        pytest.skip(f"real data not found at {path} (set FINEPOSE_SHARED)")
    return path


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    return _need(LMO)


@pytest.fixture(scope="session")
def ycb_root() -> Path:
    return _need(YCB)


@pytest.fixture(scope="session")
def lmo_dataset(lmo_root):
    from finepose.data.bop import BopDataset

    return BopDataset(lmo_root)


@pytest.fixture(scope="session")
def lmo_models(lmo_dataset):
    return lmo_dataset.load_models()


@pytest.fixture(scope="session")
def renderer():
    from finepose.render import default_renderer

    return default_renderer()


@pytest.fixture(scope="session")
def camera() -> Camera:
    return Camera.from_intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)


def model_from_trimesh(mesh: trimesh.Trimesh, obj_id: int = 1, name: str = "mesh", **kw) -> ObjectModel:
    return ObjectModel(
        obj_id=obj_id, name=name, vertices=mesh.vertices, faces=mesh.faces,
        vertex_normals=mesh.vertex_normals, **kw,
    )


@pytest.fixture(scope="session")
def box_model() -> ObjectModel:
    """An axis-aligned box 100 x 60 x 40 mm centred on the origin, flat faces (own vertices per face)."""
    mesh = trimesh.creation.box(extents=(100.0, 60.0, 40.0))
    mesh.unmerge_vertices()
    return model_from_trimesh(mesh, name="box")


@pytest.fixture(scope="session")
def cylinder_model() -> ObjectModel:
    """A cylinder of radius 30 mm and height 80 mm along +Z, with its continuous symmetry."""
    mesh = trimesh.creation.cylinder(radius=30.0, height=80.0, sections=96)
    return model_from_trimesh(mesh, name="cylinder", symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])


@pytest.fixture(scope="session")
def sphere_model() -> ObjectModel:
    return model_from_trimesh(trimesh.creation.icosphere(subdivisions=4, radius=50.0), name="sphere")


def look_at_pose(distance_mm: float, rotvec=(0.0, 0.0, 0.0), offset_xy=(0.0, 0.0)) -> Pose:
    return Pose.from_rotvec(np.asarray(rotvec, float), [offset_xy[0], offset_xy[1], distance_mm])


def noise_background(seed: int, shape=(480, 640)) -> np.ndarray:
    """A smooth random colour image (uint8 RGB): clutter without objects."""
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.uniform(40, 215, shape + (3,)).astype(np.float32), (0, 0), 3).astype(np.uint8)


@pytest.fixture(scope="session")
def scene(lmo_models, renderer):
    """LM-O objects 9 (duck) and 1 (ape) rendered on a noise background: (image, camera, truths,
    visible masks)."""
    from finepose.geometry import Viewpoint, viewpoint_to_pose

    cam = Camera.from_intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    truths = {
        9: viewpoint_to_pose(Viewpoint(60.0, 30.0, 0.0, 650.0), ray=cam.pixel_rays([[200.0, 250.0]])[0]),
        1: viewpoint_to_pose(Viewpoint(200.0, 20.0, 0.0, 600.0), ray=cam.pixel_rays([[450.0, 220.0]])[0]),
    }
    objs = [(lmo_models[k], p) for k, p in truths.items()]
    res = renderer.render(cam, objs, rgb=True, ambient=0.45)
    image = np.where((res.mask > 0)[..., None], res.rgb, noise_background(1))
    masks = {k: res.mask == i + 1 for i, k in enumerate(truths)}
    return image, cam, truths, masks


@pytest.fixture(scope="session")
def duck_ape_library(lmo_models, renderer):
    from finepose.coarse import build_library

    return build_library({k: lmo_models[k] for k in (1, 9)}, renderer, views="ico2")


def bar_in_front(mask: np.ndarray, rng: np.random.Generator, half_width_px: int) -> np.ndarray:
    """(H, W) bool: a vertical bar ``2 * half_width_px`` wide across the whole image, in front of
    ``mask`` at a column drawn from ``rng`` within the mask's extent (its pixels are what is seen
    there)."""
    xs = np.nonzero(mask)[1]
    cx = int(rng.uniform(xs.min(), xs.max()))
    bar = np.zeros_like(mask, dtype=bool)
    bar[:, cx - half_width_px:cx + half_width_px] = True
    return bar


def objects_behind(mask: np.ndarray, free_top: float = 0.25, width_px: int = 15) -> np.ndarray:
    """(H, W) bool: other objects' visible masks bordering ``mask`` all round (a band ``width_px``
    wide) except along its top ``free_top`` of the height, which borders the background."""
    import cv2

    behind = (cv2.dilate(mask.astype(np.uint8), np.ones((width_px, width_px), np.uint8)) > 0) & ~mask
    ys = np.nonzero(mask)[0]
    behind[: int(ys.min() + free_top * np.ptp(ys))] = False
    return behind
