"""BOP datasets read and written as they are (scene_camera, scene_gt, scene_gt_info, masks,
targets, results CSV). See the BOP toolkit's ``docs/bop_datasets_format.md``."""

from __future__ import annotations

import csv
import io as _io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from finepose.data.io import IMAGE_SUFFIXES, atomic_path, read_depth, read_image, read_json, read_mask, write_json
from finepose.errors import FineposeError
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose


@dataclass
class GtInstance:
    """One annotated object instance of an image (``gt_id`` is its index in ``scene_gt.json``)."""

    gt_id: int
    obj_id: int
    pose: Pose
    info: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def visib_fract(self) -> float:
        return float(self.info.get("visib_fract", 1.0))

    @property
    def bbox_visib(self) -> list[int] | None:
        return self.info.get("bbox_visib")


@dataclass
class BopImage:
    """What a BOP dataset holds for one image."""

    scene_id: int
    im_id: int
    camera: Camera
    depth_scale: float
    gt: list[GtInstance]
    scene_dir: Path
    world_pose: Pose | None = None  # world -> camera (``cam_R_w2c``, ``cam_t_w2c``), where given

    def rgb_path(self) -> Path:
        for sub in ("rgb", "gray"):
            for suffix in (".png", ".jpg", ".jpeg", ".tif"):
                p = self.scene_dir / sub / f"{self.im_id:06d}{suffix}"
                if p.is_file():
                    return p
        raise FineposeError(f"{self.scene_dir}: no rgb/ or gray/ image for image id {self.im_id}")

    def read_rgb(self) -> np.ndarray:
        return read_image(self.rgb_path(), self.camera)

    def depth_path(self) -> Path | None:
        p = self.scene_dir / "depth" / f"{self.im_id:06d}.png"
        return p if p.is_file() else None

    def read_depth(self) -> np.ndarray | None:
        """Depth in mm (H, W) or None where the dataset has no depth."""
        p = self.depth_path()
        return None if p is None else read_depth(p, self.depth_scale)

    def mask_path(self, gt_id: int, visible: bool = True) -> Path:
        return self.scene_dir / ("mask_visib" if visible else "mask") / f"{self.im_id:06d}_{gt_id:06d}.png"

    def read_mask(self, gt_id: int, visible: bool = True) -> np.ndarray | None:
        """The instance's (visible) mask, or None where the dataset has no masks."""
        p = self.mask_path(gt_id, visible)
        return read_mask(p, self.camera) if p.is_file() else None


def _int_keys(d: dict[str, Any]) -> dict[int, Any]:
    return {int(k): v for k, v in d.items()}


class BopDataset:
    """A BOP dataset folder: ``models/``, ``camera.json``, ``<split>/<scene>/...``.

    Args:
        root: dataset folder.
        split: split folder name (``test`` by default).
    """

    def __init__(self, root: str | Path, split: str = "test"):
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise FineposeError(f"{self.root}: no such dataset folder")
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise FineposeError(f"{self.root}: no split folder {split!r}")
        self._cache: dict[int, tuple[dict, dict, dict]] = {}

    # ---------------------------------------------------------------- structure
    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    def _scene(self, scene_id: int) -> tuple[dict, dict, dict]:
        if scene_id not in self._cache:
            d = self.scene_dir(scene_id)
            cams = _int_keys(read_json(d / "scene_camera.json", "scene_camera.json"))
            gts = _int_keys(read_json(d / "scene_gt.json", "scene_gt.json")) if (d / "scene_gt.json").is_file() else {}
            infos = _int_keys(read_json(d / "scene_gt_info.json")) if (d / "scene_gt_info.json").is_file() else {}
            self._cache[scene_id] = (cams, gts, infos)
        return self._cache[scene_id]

    def image_size(self, scene_id: int, im_id: int) -> tuple[int, int]:
        """``(width, height)``: from ``camera.json``, else from the image file."""
        cam_path = self.root / "camera.json"
        if cam_path.is_file():
            c = read_json(cam_path)
            if "width" in c and "height" in c:
                return int(c["width"]), int(c["height"])
        d = self.scene_dir(scene_id)
        for sub in ("rgb", "gray", "depth"):
            for p in sorted((d / sub).glob(f"{im_id:06d}.*")) if (d / sub).is_dir() else []:
                img = read_image(p)
                return img.shape[1], img.shape[0]
        raise FineposeError(f"{self.root}: cannot tell the image size (no camera.json and no image files)")

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self._scene(scene_id)[0])

    def images(self, scene_ids: Iterable[int] | None = None) -> Iterator[BopImage]:
        """Every image, in (scene id, image id) order."""
        for sid in scene_ids if scene_ids is not None else self.scene_ids():
            for iid in self.image_ids(sid):
                yield self.image(sid, iid)

    def image(self, scene_id: int, im_id: int) -> BopImage:
        cams, gts, infos = self._scene(scene_id)
        if im_id not in cams:
            raise FineposeError(f"{self.scene_dir(scene_id)}: no image id {im_id} in scene_camera.json")
        c = cams[im_id]
        w, h = self.image_size(scene_id, im_id)
        camera = Camera.from_dict(c, width=w, height=h, name=f"scene {scene_id} image {im_id} camera")
        gt = []
        for gt_id, g in enumerate(gts.get(im_id, [])):
            info = infos.get(im_id, [])
            extra = {k: v for k, v in g.items() if k not in ("cam_R_m2c", "cam_t_m2c", "obj_id")}
            gt.append(
                GtInstance(
                    gt_id=gt_id, obj_id=int(g["obj_id"]),
                    pose=Pose(g["cam_R_m2c"], g["cam_t_m2c"], name=f"scene {scene_id} image {im_id} gt {gt_id}"),
                    info=info[gt_id] if gt_id < len(info) else {}, extra=extra,
                )
            )
        world = Pose(c["cam_R_w2c"], c["cam_t_w2c"], name=f"scene {scene_id} image {im_id} cam_R_w2c") if "cam_R_w2c" in c and "cam_t_w2c" in c else None
        return BopImage(scene_id, im_id, camera, float(c.get("depth_scale", 1.0)), gt, self.scene_dir(scene_id), world)

    def targets(self, path: str | Path | None = None) -> list[dict[str, int]] | None:
        """BOP'19 targets (``test_targets_bop19.json`` in the root, or ``path``), or None if absent."""
        p = Path(path) if path is not None else self.root / "test_targets_bop19.json"
        if not p.is_file():
            if path is not None:
                raise FineposeError(f"{p}: no such targets file")
            return None
        data = read_json(p, "targets file")
        return [{k: int(v) for k, v in t.items()} for t in data]

    def load_models(self, scale: float = 1.0):
        from finepose.models.loading import load_models

        if not self.models_dir.is_dir():
            raise FineposeError(f"{self.root}: no models/ folder")
        return load_models(self.models_dir, scale=scale)


# ---------------------------------------------------------------- writers
def save_scene_camera(path: str | Path, cameras: dict[int, tuple]) -> None:
    """``{im_id: (camera, depth_scale[, world_to_camera Pose])}`` -> ``scene_camera.json``."""
    out = {}
    for k, entry in sorted(cameras.items()):
        cam, scale = entry[0], entry[1]
        row: dict[str, Any] = {"cam_K": cam.K.reshape(-1).tolist(), "depth_scale": float(scale)}
        if len(entry) > 2 and entry[2] is not None:
            row["cam_R_w2c"] = entry[2].R.reshape(-1).tolist()
            row["cam_t_w2c"] = entry[2].t.tolist()
        out[str(k)] = row
    write_json(path, out)


def save_scene_gt(path: str | Path, gts: dict[int, list[dict[str, Any]]]) -> None:
    """``{im_id: [{"obj_id", "pose": Pose, ...extra}]}`` -> ``scene_gt.json``."""
    out: dict[str, list[dict[str, Any]]] = {}
    for im_id, insts in sorted(gts.items()):
        rows = []
        for g in insts:
            row = g["pose"].to_bop() if "pose" in g else {"cam_R_m2c": g["cam_R_m2c"], "cam_t_m2c": g["cam_t_m2c"]}
            row["obj_id"] = int(g["obj_id"])
            row.update({k: v for k, v in g.items() if k not in ("pose", "obj_id", "cam_R_m2c", "cam_t_m2c")})
            rows.append(row)
        out[str(im_id)] = rows
    write_json(path, out)


def save_scene_gt_info(path: str | Path, infos: dict[int, list[dict[str, Any]]]) -> None:
    write_json(path, {str(k): v for k, v in sorted(infos.items())})


# ---------------------------------------------------------------- results CSV
RESULTS_HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclass
class BopResult:
    """One row of a BOP results CSV; ``time`` in seconds per image (-1 if unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    pose: Pose
    time: float = -1.0


def format_results_csv(results: Iterable[BopResult]) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RESULTS_HEADER)
    for r in results:
        w.writerow([
            r.scene_id, r.im_id, r.obj_id, f"{r.score:.6g}",
            " ".join(f"{x:.8g}" for x in r.pose.R.reshape(-1)),
            " ".join(f"{x:.6f}" for x in r.pose.t), f"{r.time:.6g}",
        ])
    return buf.getvalue()


def write_results_csv(path: str | Path, results: Iterable[BopResult]) -> None:
    text = format_results_csv(results)
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def read_results_csv(path: str | Path) -> list[BopResult]:
    path = Path(path)
    if not path.is_file():
        raise FineposeError(f"{path}: no such results file")
    out = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = set(RESULTS_HEADER) - set(reader.fieldnames or [])
        if missing:
            raise FineposeError(f"{path}: not a BOP results CSV (missing columns {', '.join(sorted(missing))})")
        for i, row in enumerate(reader, start=2):
            try:
                pose = Pose(np.array(row["R"].split(), float), np.array(row["t"].split(), float), name=f"{path} line {i}")
                out.append(BopResult(int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]), float(row["score"]), pose, float(row["time"])))
            except (ValueError, TypeError) as exc:
                if isinstance(exc, FineposeError):
                    raise
                raise FineposeError(f"{path} line {i}: {exc}") from None
    return out


def write_mask_png(path: Path, mask: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
        raise FineposeError(f"{path}: cannot write mask")


__all__ = [
    "BopDataset", "BopImage", "BopResult", "GtInstance", "IMAGE_SUFFIXES", "RESULTS_HEADER", "atomic_path",
    "format_results_csv", "read_results_csv", "save_scene_camera", "save_scene_gt", "save_scene_gt_info",
    "write_mask_png", "write_results_csv",
]
