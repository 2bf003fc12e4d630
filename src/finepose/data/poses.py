"""``poses.json``: what ``finepose estimate`` found in one image, for people and programs.

One object per detection: object id and name, ``R`` (9, row-major) and ``t`` (3, mm) mapping model
to camera, ``score`` (0..1), ``box`` ``[x, y, w, h]`` (px) of the visible part, ``mask`` as COCO
RLE (``{"size": [H, W], "counts": str}``, decodable with ``pycocotools.mask.decode``),
``hidden_fraction`` and the depth order (``behind`` / ``in_front_of``: indices into the list);
articulated objects also ``joints`` (joint name -> value, rad or mm); found on a known table
(``--table``) ``table_depth_misfit`` and ``table_tilt_deg`` (how far from resting on it); with a view
network (``--view-net``) ``view_log_prob``, how likely the network finds the pose (null where no
exemplar is near it).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from finepose.data.io import read_json
from finepose.errors import FineposeError
from finepose.estimate import Estimate
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose

POSES_FORMAT = "finepose-poses"


def mask_to_rle(mask: np.ndarray) -> dict[str, Any]:
    """COCO run-length encoding of an (H, W) mask, JSON-ready."""
    from pycocotools import mask as cmask

    rle = cmask.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}


def rle_to_mask(rle: Mapping[str, Any]) -> np.ndarray:
    """The (H, W) bool mask of a :func:`mask_to_rle` record."""
    from pycocotools import mask as cmask

    return cmask.decode({"size": list(rle["size"]), "counts": str(rle["counts"]).encode("ascii")}).astype(bool)


def estimates_record(image: str, camera: Camera, estimates: Sequence[Estimate], names: Mapping[int, str],
                     time_s: float | None = None) -> dict[str, Any]:
    """The ``poses.json`` content for one image's estimates (those without a pose are left out)."""
    objs = []
    for e in estimates:
        if not e.ok:
            continue
        mask = e.extra.get("mask")
        objs.append({
            "obj_id": int(e.obj_id), "name": names.get(int(e.obj_id), str(e.obj_id)),
            "R": e.pose.R.reshape(-1).tolist(), "t": e.pose.t.tolist(), "score": float(e.score),
            "box": [float(v) for v in e.box] if e.box is not None else None,
            "mask": mask_to_rle(mask) if mask is not None else None,
            "hidden_fraction": e.extra.get("hidden_fraction"),
            "behind": e.extra.get("behind", []), "in_front_of": e.extra.get("in_front_of", []),
        })
        if "joints" in e.extra:  # articulated objects: joint values, rad / mm
            objs[-1]["joints"] = {k: float(v) for k, v in e.extra["joints"].items()}
        for k in ("table_depth_misfit", "table_tilt_deg"):  # found on a known table
            if k in e.extra:
                objs[-1][k] = float(e.extra[k])
        if "view_log_prob" in e.extra:  # with a view network; null where it cannot tell
            q = float(e.extra["view_log_prob"])
            objs[-1]["view_log_prob"] = q if math.isfinite(q) else None
    return {"format": POSES_FORMAT, "version": 1, "image": image, "width": camera.width, "height": camera.height,
            "K": camera.K.reshape(-1).tolist(), "time_s": time_s, "objects": objs}


def read_poses_json(path: str | Path) -> list[tuple[int, Pose, float]]:
    """``(obj_id, pose, score)`` of every object of a ``poses.json``."""
    d = read_json(path, "poses file")
    if not isinstance(d, dict) or d.get("format") != POSES_FORMAT:
        raise FineposeError(f"{path}: not a finepose poses.json")
    return [(int(o["obj_id"]), Pose(np.array(o["R"]).reshape(3, 3), np.array(o["t"])), float(o["score"])) for o in d["objects"]]
