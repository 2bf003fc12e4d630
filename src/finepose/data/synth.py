"""Synthetic tabletop scenes in BOP format (``finepose synth``).

Objects rest on a table plane in stable poses (trimesh's stable poses of the mesh, a random turn
about the table normal, collision-free placement on a footprint grid, so they may touch and hide
each other), among distractor shapes. Cameras look at the table from elevations of 10-70 deg at
varied distances and rolls. Table and background textures come from procedural patterns and from
the real photographs that ship with scikit-image; light direction and strength, sensor noise and
blur vary. Models without colour get a random plain colour per instance, so the output stays a test
of texture-less CAD models.

World frame: the table is the plane z = 0, +z up (the viewpoint convention's "up").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from finepose.data.bop import BopImage, GtInstance, save_scene_camera, save_scene_gt, save_scene_gt_info, write_mask_png
from finepose.data.gt_info import compute_gt_info
from finepose.data.io import atomic_path, write_image, write_json
from finepose.errors import FineposeError
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.geometry.viewpoint import viewpoint_rotation
from finepose.models.loading import save_bop_models
from finepose.models.object_model import ObjectModel
from finepose.models.resting import RestingPoses, resting_poses
from finepose.render.renderer import Renderer

DEPTH_SCALE = 0.1  # depth PNG units: 0.1 mm (values up to 6.5 m)
_GRID_MM = 4.0     # footprint occupancy grid resolution


@dataclass
class SynthConfig:
    """What to generate. Angles in degrees, distances in mm."""

    scenes: int = 20
    images_per_scene: int = 5
    objects: tuple[int, int] = (3, 6)
    distractors: tuple[int, int] = (1, 4)
    width: int = 640
    height: int = 480
    focal_px: float | None = None  # default: LM-O's (572 px at 640 wide)
    elevation_deg: tuple[float, float] = (10.0, 70.0)
    roll_deg: tuple[float, float] = (-25.0, 25.0)
    distance_mm: tuple[float, float] = (450.0, 1300.0)
    seed: int = 0
    split: str = "test"
    rest: str = "stable"  # "stable": any stable resting pose; "upright": standing on the model's own z axis

    def __post_init__(self) -> None:
        if self.rest not in ("stable", "upright"):
            raise FineposeError(f"--rest must be stable or upright, got {self.rest!r}")
        lo, hi = self.objects
        if not (1 <= lo <= hi):
            raise FineposeError(f"--objects must be MIN-MAX with 1 <= MIN <= MAX, got {lo}-{hi}")
        if self.scenes < 1 or self.images_per_scene < 1:
            raise FineposeError("--scenes and --images-per-scene must be at least 1")
        if self.width < 16 or self.height < 16:
            raise FineposeError(f"image size {self.width}x{self.height} is too small")

    def camera(self) -> Camera:
        f = self.focal_px if self.focal_px is not None else 572.4114 * self.width / 640.0
        return Camera.from_intrinsics(f, f, self.width / 2.0, self.height / 2.0, self.width, self.height)


@dataclass
class _Placed:
    model: ObjectModel
    world: Pose  # model -> world
    color: tuple[float, float, float] | None
    annotated: bool
    obj_id: int = 0
    joints: dict | None = None  # articulated objects: the joint values it was posed at


# ---------------------------------------------------------------- appearance
def _photos() -> list[np.ndarray]:
    """Real photographs bundled with scikit-image (no download), as RGB uint8."""
    import skimage.data as sd

    out = []
    for name in ("astronaut", "brick", "chelsea", "coffee", "grass", "gravel", "rocket", "immunohistochemistry",
                 "hubble_deep_field", "retina", "camera", "moon", "coins", "colorwheel"):
        try:
            img = getattr(sd, name)()
        except Exception:  # a sample missing from this scikit-image build
            continue
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        out.append(np.ascontiguousarray(img[..., :3].astype(np.uint8)))
    return out


def _procedural(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    import cv2

    kind = rng.integers(4)
    c1, c2 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    if kind == 0:  # checkerboard / tiles
        n = rng.integers(4, 24)
        t = ((xx // (size / n) + yy // (size / n)) % 2)[..., None]
    elif kind == 1:  # wood-like rings
        cx, cy = rng.uniform(-size, 2 * size, 2)
        r = np.hypot(xx - cx, yy - cy)
        noise = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 8) * 30
        t = (0.5 + 0.5 * np.sin((r + noise) / rng.uniform(3, 12)))[..., None]
    elif kind == 2:  # smooth blobs
        t = cv2.GaussianBlur(rng.uniform(0, 1, (size, size)).astype(np.float32), (0, 0), rng.uniform(4, 30))
        t = ((t - t.min()) / max(np.ptp(t), 1e-6))[..., None]
    else:  # stripes
        a = rng.uniform(0, np.pi)
        t = (0.5 + 0.5 * np.sign(np.sin((np.cos(a) * xx + np.sin(a) * yy) / rng.uniform(4, 30))))[..., None]
    img = c1 * t + c2 * (1 - t)
    img += rng.normal(0, rng.uniform(2, 12), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _texture(rng: np.random.Generator, photos: list[np.ndarray]) -> np.ndarray:
    if photos and rng.uniform() < 0.5:
        img = photos[rng.integers(len(photos))].astype(np.float32)
        img *= rng.uniform(0.6, 1.3, 3)  # tint
        return np.clip(img, 0, 255).astype(np.uint8)
    return _procedural(rng)


def _quad_model(size_mm: float, texture: np.ndarray, repeats: float, name: str) -> ObjectModel:
    h = size_mm / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float64)
    uv = np.array([[0, 0], [repeats, 0], [repeats, repeats], [0, repeats]], np.float32)
    return ObjectModel(0, name, v, np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0, 0, 1.0], (4, 1)), uv=uv, texture=texture)


def _distractor(rng: np.random.Generator) -> ObjectModel:
    import trimesh

    s = rng.uniform(25, 110)
    kind = rng.integers(4)
    if kind == 0:
        mesh = trimesh.creation.box(extents=rng.uniform(0.4, 1.0, 3) * s)
    elif kind == 1:
        mesh = trimesh.creation.cylinder(radius=s * rng.uniform(0.2, 0.5), height=s, sections=32)
    elif kind == 2:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=s * 0.4)
    else:
        mesh = trimesh.creation.cone(radius=s * 0.4, height=s, sections=32)
    return ObjectModel(0, "distractor", mesh.vertices, mesh.faces, mesh.vertex_normals)


# ---------------------------------------------------------------- placement
class _Footprints:
    """Occupancy grid of the table (mm) for collision-free placement (touching allowed)."""

    def __init__(self, radius_mm: float):
        self.radius = radius_mm
        self.n = int(np.ceil(2 * radius_mm / _GRID_MM)) + 1
        self.grid = np.zeros((self.n, self.n), np.uint8)

    def _cells(self, poly_mm: np.ndarray) -> np.ndarray:
        import cv2

        m = np.zeros_like(self.grid)
        pts = np.round((poly_mm + self.radius) / _GRID_MM).astype(np.int32)
        cv2.fillConvexPoly(m, pts, 1)
        return m

    def try_place(self, poly_mm: np.ndarray) -> bool:
        cells = self._cells(poly_mm)
        # Edge cells may overlap (objects touch); interiors may not.
        import cv2

        inner = cv2.erode(cells, np.ones((3, 3), np.uint8))
        if np.any(inner & self.grid):
            return False
        self.grid |= cells
        return True


def _place(rng, fp: _Footprints, stable: RestingPoses, radius: float) -> Pose | None:
    for _ in range(60):
        k = rng.choice(len(stable.probs), p=stable.probs)
        yaw = rng.uniform(0, 2 * np.pi)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        r, a = radius * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        xy = np.array([r * np.cos(a), r * np.sin(a)])
        poly = stable.footprints[k] @ Rz[:2, :2].T + xy
        if np.abs(poly).max() >= fp.radius - _GRID_MM:
            continue
        if fp.try_place(poly):
            T = stable.transforms[k]
            R = Rz @ T[:3, :3]
            t = Rz @ T[:3, 3] + np.array([xy[0], xy[1], 0.0])
            return Pose(R, t)
    return None


def _camera_pose(rng, cfg: SynthConfig, camera: Camera, centre: np.ndarray, extent_mm: float) -> Pose:
    """World -> camera pose looking at ``centre`` from a random viewpoint that keeps the scene in view."""
    az = rng.uniform(0, 360)
    el = rng.uniform(*cfg.elevation_deg)
    roll = rng.uniform(*cfg.roll_deg)
    half_fov = np.arctan(min(camera.width, camera.height) / (2 * camera.fx))
    d_fit = extent_mm / np.tan(half_fov) / 0.85
    lo, hi = cfg.distance_mm
    d = float(np.clip(rng.uniform(lo, hi), max(lo, d_fit), max(hi, d_fit)))
    R = viewpoint_rotation(az, el, roll)
    look = np.append(centre + rng.normal(0, 0.15 * extent_mm, 2), rng.uniform(10, 40))
    return Pose(R, np.array([0.0, 0.0, d]) - R @ look)


# ---------------------------------------------------------------- main entry
def _image_effects(rng, rgb: np.ndarray) -> np.ndarray:
    import cv2

    img = rgb.astype(np.float32) * rng.uniform(0.75, 1.25)
    sigma = rng.uniform(0.0, 1.0)
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img += rng.normal(0, rng.uniform(1.5, 6.0), img.shape)
    return np.clip(img, 0, 255).round().astype(np.uint8)


def generate(
    models: Mapping[int, ObjectModel],
    out_dir: str | Path,
    config: SynthConfig,
    renderer: Renderer,
    on_image: Callable[[], None] | None = None,
    distractor_models: Sequence[ObjectModel] = (),
) -> Path:
    """Write a BOP dataset of synthetic tabletop scenes to ``out_dir`` and return its path.

    ``distractor_models``: meshes (mm) that may stand in for the distractor shapes, unannotated:
    each distractor is one of them, drawn at random, half of the time (models without colour get a
    random plain colour). Real clutter — other household objects — teaches a detector more than
    boxes and cones do; without them the output is the same as before the option.

    The folder appears only when complete (it is written beside the target and moved in place)."""
    if not models:
        raise FineposeError("no models to place")
    from finepose.models.articulated import ArticulatedModel

    if any(isinstance(m, ArticulatedModel) for m in distractor_models):
        raise FineposeError("distractor models must be rigid meshes, not articulated (URDF) models")
    annotated = {_mesh_key(m) for m in models.values() if not isinstance(m, ArticulatedModel)}
    for m in distractor_models:
        if _mesh_key(m) in annotated:  # the object unannotated in some images would teach a detector to miss it
            raise FineposeError(f"distractor model {m.name} is the same mesh as one of the annotated models")
        if m.diameter_mm < 5.0:  # metre meshes read at scale 1: a fifth of a millimetre, never seen
            raise FineposeError(f"distractor model {m.name}: {m.diameter_mm:.3g} mm across; wrong --distractor-scale "
                                "(1000 for meshes in metres)?")
    clutter = [(m, resting_poses(m, 3)) for m in distractor_models]
    out_dir = Path(out_dir)
    camera = config.camera()
    photos = _photos()
    # Articulated objects rest in poses of their sampled configuration, found per instance.
    stables = {k: resting_poses(m, upright=config.rest == "upright") for k, m in models.items() if not isinstance(m, ArticulatedModel)}
    ids = sorted(models)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        save_bop_models(dict(models), tmp / "models")
        write_json(tmp / "camera.json", {**{k: v for k, v in camera.to_dict().items() if k != "cam_K"}, "depth_scale": DEPTH_SCALE})
        for scene_id in range(1, config.scenes + 1):
            _write_scene(scene_id, tmp / config.split / f"{scene_id:06d}", models, ids, stables, photos, camera, config, renderer,
                         on_image, clutter)
    return out_dir


def _mesh_key(m: ObjectModel) -> tuple[int, float]:
    """What tells two meshes apart whatever their files are called (BOP names repeat across sets)."""
    return len(m.vertices), round(float(m.diameter_mm), 3)


def _write_scene(scene_id, scene_dir: Path, models, ids, stables, photos, camera, cfg: SynthConfig, renderer, on_image,
                 clutter=()) -> None:
    import cv2

    rng = np.random.default_rng([cfg.seed, scene_id])
    n_obj = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
    chosen = list(rng.choice(ids, size=n_obj, replace=n_obj > len(ids)))
    diam = np.mean([models[i].diameter_mm for i in chosen])
    radius = diam * (0.25 + 0.25 * np.sqrt(n_obj))  # packed: objects touch and hide each other
    fp = _Footprints(radius + 2 * diam)
    placed: list[_Placed] = []
    for obj_id in chosen:
        m = models[obj_id]
        joints = None
        if obj_id in stables:
            stable = stables[obj_id]
        else:  # articulated: a configuration uniform within the limits, then its resting poses
            joints = m.sample_q(rng)
            m = m.posed(joints)
            stable = resting_poses(m, upright=cfg.rest == "upright")
        pose = _place(rng, fp, stable, radius)
        if pose is None:
            continue
        color = None if m.has_color else tuple(rng.uniform(0.15, 0.95, 3))
        placed.append(_Placed(m, pose, color, True, int(obj_id), joints))
    if not placed:
        raise FineposeError(f"scene {scene_id}: no object could be placed on the table")
    for _ in range(int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))):
        reach = radius * 1.3
        if clutter and rng.uniform() < 0.5:  # drawn only with distractor models: the output is unchanged without
            d, stable = clutter[int(rng.integers(len(clutter)))]
            reach += d.diameter_mm / 2  # a large one finds room around the packed objects
        else:
            d = _distractor(rng)
            stable = resting_poses(d, 3)
        pose = _place(rng, fp, stable, reach)
        if pose is not None:
            color = tuple(rng.uniform(0.1, 0.95, 3))  # drawn for coloured meshes too: the same draws either way
            placed.append(_Placed(d, pose, None if d.has_color else color, False))
    table = _quad_model(6000.0, _texture(rng, photos), float(rng.uniform(4, 14)), "table")
    background = cv2.resize(_texture(rng, photos), (camera.width, camera.height), interpolation=cv2.INTER_LINEAR)
    centre = np.mean([p.world.t[:2] for p in placed if p.annotated], axis=0)
    extent = max(np.linalg.norm(p.world.t[:2] - centre) + p.model.diameter_mm / 2 for p in placed if p.annotated)

    cams: dict[int, tuple[Camera, float]] = {}
    gts: dict[int, list[dict]] = {}
    infos: dict[int, list[dict]] = {}
    annotated = [p for p in placed if p.annotated]
    (scene_dir / "rgb").mkdir(parents=True)
    (scene_dir / "depth").mkdir()
    (scene_dir / "mask").mkdir()
    (scene_dir / "mask_visib").mkdir()
    for im_id in range(cfg.images_per_scene):
        T_wc = _camera_pose(rng, cfg, camera, centre, extent)
        scene = [(p.model, T_wc @ p.world) for p in placed] + [(table, T_wc)]
        colors = [p.color for p in placed] + [None]
        light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.9), 1.0])
        res = renderer.render(camera, scene, rgb=True, light_dir=light, ambient=float(rng.uniform(0.25, 0.6)), colors=colors)
        rgb = np.where((res.mask > 0)[..., None], res.rgb, background)
        rgb = _image_effects(rng, rgb)
        write_image(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)
        depth_units = np.clip(np.round(res.depth / DEPTH_SCALE), 0, 65535).astype(np.uint16)
        write_image(scene_dir / "depth" / f"{im_id:06d}.png", depth_units)
        gt = [GtInstance(k, p.obj_id, T_wc @ p.world, extra={"joints": p.joints} if p.joints else {}) for k, p in enumerate(annotated)]
        image = BopImage(scene_id, im_id, camera, DEPTH_SCALE, gt, scene_dir)
        insts = compute_gt_info(image, models, renderer, depth_mm=depth_units.astype(np.float32) * DEPTH_SCALE)
        for g, x in zip(gt, insts):
            write_mask_png(scene_dir / "mask" / f"{im_id:06d}_{g.gt_id:06d}.png", x.mask)
            write_mask_png(scene_dir / "mask_visib" / f"{im_id:06d}_{g.gt_id:06d}.png", x.mask_visib)
        cams[im_id] = (camera, DEPTH_SCALE, T_wc)
        gts[im_id] = [{"obj_id": g.obj_id, "pose": g.pose, **g.extra} for g in gt]
        infos[im_id] = [x.info for x in insts]
        if on_image is not None:
            on_image()
    renderer.forget(table)
    for p in placed:
        if p.joints is not None:
            renderer.forget(p.model)
    save_scene_camera(scene_dir / "scene_camera.json", cams)
    save_scene_gt(scene_dir / "scene_gt.json", gts)
    save_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
