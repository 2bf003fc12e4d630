"""File I/O at the edges: JSON, images, masks, cameras and poses, written atomically."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from finepose.errors import FineposeError
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


# ---------------------------------------------------------------- atomic writes
@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it vanishes.

    Works for files and for folders (the caller creates what it needs at the yielded path)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()
    try:
        yield tmp
        if path.is_dir() and tmp.is_dir():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    raise TypeError(f"cannot write {type(o).__name__} as JSON")


def json_safe(x: Any) -> Any:
    """``x`` (nested dicts, lists, tuples) as strict JSON can hold it: inf / nan become null,
    numpy scalars plain numbers."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def dumps_json(data: Any) -> str:
    """JSON with one top-level key per line and one list entry per line (the BOP files' shape)."""
    if isinstance(data, dict) and data and all(isinstance(v, (dict, list)) for v in data.values()):
        lines = []
        for k, v in data.items():
            if isinstance(v, list):
                inner = ",\n    ".join(json.dumps(x, default=_json_default) for x in v)
                lines.append(f'  {json.dumps(str(k))}: [\n    {inner}\n  ]' if v else f'  {json.dumps(str(k))}: []')
            else:
                lines.append(f"  {json.dumps(str(k))}: {json.dumps(v, default=_json_default)}")
        return "{\n" + ",\n".join(lines) + "\n}\n"
    return json.dumps(data, indent=2, default=_json_default) + "\n"


def write_json(path: str | Path, data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(dumps_json(data))


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    path = Path(path)
    if not path.is_file():
        raise FineposeError(f"{path}: no such {what}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FineposeError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FineposeError(f"{path}: cannot read ({exc})") from None


# ---------------------------------------------------------------- images
def read_image(path: str | Path, camera: Camera | None = None) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3); grey and RGBA are converted, 16-bit scaled to 8-bit.

    With ``camera``, its size must match the image's."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FineposeError(f"{path}: no such image file")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise FineposeError(f"{path}: not an image format that can be read (try PNG or JPEG)")
    if img.dtype == np.uint16:
        img = (img / 257.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)
    if camera is not None:
        camera.check_image(img, str(path))
    return np.ascontiguousarray(img)


def read_mask(path: str | Path, camera: Camera | None = None) -> np.ndarray:
    """A mask image as bool (H, W): any non-zero pixel is in the mask."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FineposeError(f"{path}: no such mask file")
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise FineposeError(f"{path}: not a readable mask image")
    if m.ndim == 3:
        m = m.max(axis=2)
    if camera is not None:
        camera.check_image(m, str(path))
    return m > 0


def read_depth(path: str | Path, depth_scale: float = 1.0) -> np.ndarray:
    """A BOP depth PNG (uint16) as float32 mm (raw value times ``depth_scale``)."""
    import cv2

    path = Path(path)
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise FineposeError(f"{path}: no readable depth image")
    return d.astype(np.float32) * float(depth_scale)


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB (H, W, 3), RGBA (H, W, 4) or grey (H, W) uint8/uint16 image atomically (format
    from the suffix)."""
    import cv2

    path = Path(path)
    img = np.asarray(image)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix or ".png", img)
    if not ok:
        raise FineposeError(f"{path}: cannot encode an image with this suffix")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


# ---------------------------------------------------------------- cameras and poses
def read_camera(
    path: str | Path,
    width: int | None = None,
    height: int | None = None,
    image_id: int | None = None,
    default_size: tuple[int, int] | None = None,
) -> Camera:
    """A camera from JSON: BOP ``camera.json``, one ``scene_camera.json`` entry, or a whole
    ``scene_camera.json`` with ``image_id`` picking the entry (or its only entry).

    ``width``/``height`` override the JSON's size; ``default_size`` (width, height), e.g. from the
    image at hand, is used only where the JSON has none."""
    d = read_json(path, "camera file")
    if isinstance(d, dict) and "cam_K" not in d and "fx" not in d and "K" not in d:
        keys = [k for k in d if str(k).lstrip("-").isdigit()]
        if keys:
            if image_id is None and len(keys) > 1:
                raise FineposeError(f"{path}: holds cameras for {len(keys)} images; say which with --image-id")
            key = str(image_id) if image_id is not None else keys[0]
            if key not in d:
                raise FineposeError(f"{path}: no camera for image id {image_id}")
            d = d[key]
    if default_size is not None and isinstance(d, dict):
        if width is None and "width" not in d and "im_width" not in d:
            width = default_size[0]
        if height is None and "height" not in d and "im_height" not in d:
            height = default_size[1]
    return Camera.from_dict(d, width=width, height=height, name=str(path))


def read_pose(path: str | Path, index: int = 0) -> Pose:
    """A pose from JSON: ``{"R", "t"}``, BOP ``{"cam_R_m2c", "cam_t_m2c"}``, ``{"matrix"}``, or a list
    of those (``index`` picks one)."""
    d = read_json(path, "pose file")
    if isinstance(d, list):
        if not d:
            raise FineposeError(f"{path}: the pose list is empty")
        if not 0 <= index < len(d):
            raise FineposeError(f"{path}: has {len(d)} poses, no index {index}")
        d = d[index]
    return Pose.from_dict(d, name=str(path))
