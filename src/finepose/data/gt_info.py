"""``scene_gt_info.json`` and ``mask/``, ``mask_visib/`` computed from models and poses exactly as the
BOP toolkit's ``calc_gt_info.py`` and ``calc_gt_masks.py`` define them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from finepose.data.bop import BopDataset, BopImage
from finepose.errors import FineposeError
from finepose.geometry.projection import depth_to_distance
from finepose.models.object_model import ObjectModel
from finepose.render.renderer import Renderer

VISIB_DELTA_MM = 15.0


@dataclass
class InstanceGt:
    """Per-instance result: the BOP info dict plus the full and visible masks (H, W) bool."""

    info: dict[str, Any]
    mask: np.ndarray
    mask_visib: np.ndarray


def bbox_from_mask(ys: np.ndarray, xs: np.ndarray) -> list[int]:
    """BOP box ``[x_min, y_min, x_max - x_min, y_max - y_min]`` of pixel coordinates (no +1)."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


def visible_mask(dist_model: np.ndarray, dist_test: np.ndarray, delta_mm: float = VISIB_DELTA_MM) -> np.ndarray:
    """BOP'19 visibility: model pixels whose distance is within ``delta_mm`` of the test distance image
    (or where the test image has no measurement)."""
    return (dist_model > 0) & (((dist_model - dist_test) <= delta_mm) | (dist_test == 0))


def instance_model(model, gt) -> ObjectModel:
    """The rigid mesh of one annotated instance: the model itself, or an articulated model posed at
    the instance's ``joints`` (from ``scene_gt.json``)."""
    from finepose.models.articulated import ArticulatedModel, rigid_model

    if isinstance(model, ArticulatedModel) and "joints" not in gt.extra:
        raise FineposeError(f"object {gt.obj_id} is articulated but its scene_gt entry {gt.gt_id} has no joints")
    return rigid_model(model, gt.extra.get("joints"))


def compute_gt_info(
    image: BopImage,
    models: Mapping[int, ObjectModel],
    renderer: Renderer,
    depth_mm: np.ndarray | None = None,
    delta_mm: float = VISIB_DELTA_MM,
) -> list[InstanceGt]:
    """BOP ground-truth info and masks for every annotated instance of one image.

    ``bbox_obj`` and ``px_count_all`` count the whole silhouette on a canvas three times the image
    size centred on it (parts outside the image included). Visibility compares each instance's
    distance image with ``depth_mm`` (the dataset's depth, if any) or, without depth, with the
    render of all annotated objects together (so only mutual occlusion counts). Without depth,
    ``px_count_valid`` counts the silhouette pixels inside the image (all of them are "measured").
    """
    cam = image.camera
    W, H = cam.width, cam.height
    K = cam.K
    insts = [(instance_model(models[g.obj_id], g), g.pose) for g in image.gt]
    if depth_mm is None:
        scene_depth = renderer.render(cam, insts).depth if insts else np.zeros((H, W), np.float32)
    else:
        scene_depth = np.asarray(depth_mm, dtype=np.float32)
        cam.check_image(scene_depth, "depth image")
    dist_im = depth_to_distance(scene_depth, K)
    canvas = (-W, -H, 2 * W, 2 * H)  # the toolkit's 3x canvas, image in the middle
    out: list[InstanceGt] = []
    for model, pose in insts:
        res, (x0, y0) = renderer.render_window(cam, model, pose, bounds=canvas)
        sil = res.mask > 0
        ys_all, xs_all = np.nonzero(sil)
        xs_all = xs_all + x0
        ys_all = ys_all + y0
        # Cut the window to the image to get the in-image depth of this instance alone.
        depth_gt = np.zeros((H, W), np.float32)
        ix0, iy0 = max(x0, 0), max(y0, 0)
        ix1, iy1 = min(x0 + sil.shape[1], W), min(y0 + sil.shape[0], H)
        if ix1 > ix0 and iy1 > iy0:
            depth_gt[iy0:iy1, ix0:ix1] = res.depth[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
        dist_gt = depth_to_distance(depth_gt, K)
        mask = dist_gt > 0
        visib = visible_mask(dist_gt, dist_im, delta_mm)
        px_all = int(sil.sum())
        px_visib = int(visib.sum())
        px_valid = int((dist_im[mask] > 0).sum()) if depth_mm is not None else int(mask.sum())
        ys_v, xs_v = np.nonzero(visib)
        info = {
            "bbox_obj": bbox_from_mask(ys_all, xs_all) if px_visib > 0 else [-1, -1, -1, -1],
            "bbox_visib": bbox_from_mask(ys_v, xs_v),
            "px_count_all": px_all,
            "px_count_valid": px_valid,
            "px_count_visib": px_visib,
            "visib_fract": px_visib / px_all if px_all > 0 else 0.0,
        }
        out.append(InstanceGt(info=info, mask=mask, mask_visib=visib))
    for (model, _), g in zip(insts, image.gt):
        if model is not models[g.obj_id]:
            renderer.forget(model)  # a posed articulated mesh, used once
    return out


def iter_dataset_gt(
    dataset: BopDataset,
    renderer: Renderer,
    delta_mm: float = VISIB_DELTA_MM,
    on_image: Callable[[], None] | None = None,
) -> Iterator[tuple[BopImage, list[InstanceGt]]]:
    """:func:`compute_gt_info` for every image of ``dataset`` (scene, then image order), using the
    dataset's depth where it has any. ``on_image`` is called after each image (progress)."""
    models = dataset.load_models()
    for im in dataset.images():
        missing = sorted({g.obj_id for g in im.gt} - set(models))
        if missing:
            raise FineposeError(f"{dataset.scene_dir(im.scene_id)}: scene_gt.json uses object ids {missing} with no model")
        yield im, compute_gt_info(im, models, renderer, depth_mm=im.read_depth(), delta_mm=delta_mm)
        if on_image is not None:
            on_image()
