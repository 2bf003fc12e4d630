"""Silhouette contours: model side (from renders, with 3D points) and image side (from masks).

All contour points are image coordinates in the package's pixel convention (pixel ``(i, j)`` spans
``[i, i+1) x [j, j+1)``): a boundary pixel ``(i, j)`` gives the point ``(i + 0.5, j + 0.5)``. Both
sides take the centres of the mask's outermost pixels, so their half-pixel inset cancels when one is
aligned to the other. Points run with positive signed area in (x, y) coordinates (clockwise on a
screen, whose y points down); tangent angles are radians in ``(-pi, pi]`` along that direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from finepose.errors import FineposeError
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.geometry.projection import backproject
from finepose.models.object_model import ObjectModel
from finepose.render.renderer import Renderer


@dataclass
class Contour:
    """An ordered closed contour of N points.

    Attributes:
        points: (N, 2) image coordinates, px.
        tangents: (N,) tangent angle along the contour, radians.
        occluded: (N,) True where the stretch carries no evidence (image border, another object,
            the given box's border).
        points_3d: (N, 3) model-frame points (mm) for a model contour, None for an image contour.
    """

    points: np.ndarray
    tangents: np.ndarray
    occluded: np.ndarray
    points_3d: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    @property
    def visible(self) -> np.ndarray:
        return ~self.occluded


def join_contours(*contours: Contour) -> Contour:
    """Image contours' points one after another (no 3D points): a mask outline of several loops."""
    if len(contours) == 1:
        return contours[0]
    return Contour(np.vstack([c.points for c in contours]), np.concatenate([c.tangents for c in contours]),
                   np.concatenate([c.occluded for c in contours]))


def signed_area(points: np.ndarray) -> float:
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def closed_length(points: np.ndarray) -> float:
    """Length (px) of the closed polyline ``points`` (M, 2)."""
    pts = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1).sum())


def resample_closed(points: np.ndarray, n_points: int, *extra: np.ndarray) -> tuple[np.ndarray, ...]:
    """``n_points`` positions evenly spaced by arc length along the closed polyline ``points`` (M, 2),
    with every array of ``extra`` ((M, k) values at the vertices) interpolated alike."""
    pts = np.asarray(points, dtype=np.float64)
    closed = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 0:
        s = np.zeros(n_points)
    else:
        s = np.arange(n_points) * (total / n_points)
    out = [np.column_stack([np.interp(s, cum, closed[:, k]) for k in range(2)])]
    for e in extra:
        ec = np.vstack([e, e[:1]])
        out.append(np.column_stack([np.interp(s, cum, ec[:, k]) for k in range(ec.shape[1])]))
    return tuple(out)


def tangent_angles(points: np.ndarray, span: int = 1) -> np.ndarray:
    """Tangent direction (radians) at each point of a closed contour, from the neighbours ``span``
    steps before and after."""
    n = len(points)
    i = np.arange(n)
    # What np.roll(points, -span) - np.roll(points, span) gives, at a third of its cost (LM-ICP
    # takes it every iteration).
    d = points[(i + span) % n] - points[(i - span) % n] if n else np.zeros((0, 2))
    return np.arctan2(d[:, 1], d[:, 0])


def _outer_boundary(mask: np.ndarray, what: str) -> np.ndarray:
    """Outer boundary pixels (M, 2) as (column, row) of the largest connected region of ``mask``."""
    import cv2

    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise FineposeError(f"{what}: empty mask, no contour")
    c = max(contours, key=lambda c: (cv2.contourArea(c), len(c)))
    return c.reshape(-1, 2).astype(np.int64)


def _oriented(boundary: np.ndarray) -> np.ndarray:
    if len(boundary) >= 3 and signed_area(boundary.astype(np.float64)) < 0:
        return boundary[::-1]
    return boundary


def _regions(mask: np.ndarray):
    """``cv2.findContours`` in two levels (regions' outer boundaries, their holes), and the index
    of the largest region's outer boundary (None for an empty mask)."""
    import cv2

    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, hierarchy = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return contours, hierarchy, None
    top = [i for i in range(len(contours)) if hierarchy[0, i, 3] < 0]
    return contours, hierarchy, max(top, key=lambda i: (cv2.contourArea(contours[i]), len(contours[i])))


def _big_enough(c, min_area_px: float) -> bool:
    import cv2

    return cv2.contourArea(c) >= min_area_px and len(c) >= 8


def mask_boundaries(mask: np.ndarray, min_area_px: float = 16.0, what: str = "mask"
                    ) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Boundary pixels (M, 2) as (column, row), from one two-level contour trace of ``mask``: the
    largest region's outer boundary (as :func:`_outer_boundary` gives it, running with positive
    signed area), the outer boundaries of the other regions of at least ``min_area_px`` (pieces of
    an object that something in front cuts apart; positive too), and the largest region's holes
    of at least ``min_area_px`` (a pair of scissors' finger loops: the region's own pixels round
    each hole, running with negative signed area, so that the tangent turned by -90 deg points out
    of the region, into the hole, as on the outer boundary)."""
    contours, hierarchy, outer = _regions(mask)
    if outer is None:
        raise FineposeError(f"{what}: empty mask, no contour")
    others = [_oriented(contours[i].reshape(-1, 2).astype(np.int64)) for i in range(len(contours))
              if hierarchy[0, i, 3] < 0 and i != outer and _big_enough(contours[i], min_area_px)]
    holes = []
    child = hierarchy[0, outer, 2]
    while child >= 0:
        if _big_enough(contours[child], min_area_px):
            b = contours[child].reshape(-1, 2).astype(np.int64)
            holes.append(b[::-1] if signed_area(b.astype(np.float64)) > 0 else b)
        child = hierarchy[0, child, 0]
    return _oriented(contours[outer].reshape(-1, 2).astype(np.int64)), others, holes


# How far (px) from something seen in front of it an object's outline counts as hidden.
OCCLUDER_RADIUS_PX = 2.5


def border_flags(points: np.ndarray, shape: tuple[int, int], box: tuple[float, float, float, float] | None = None,
                 border_px: float = 1.5) -> np.ndarray:
    """(N,) True where mask outline points (N, 2) lie within ``border_px`` of the border of an image
    of ``shape`` (H, W) or of ``box`` ``(x, y, w, h)``: the object may go on past it."""
    H, W = shape[:2]
    x, y = points[:, 0], points[:, 1]
    flags = (x < border_px + 0.5) | (y < border_px + 0.5) | (x > W - 0.5 - border_px) | (y > H - 0.5 - border_px)
    if box is not None:
        bx, by, bw, bh = box
        flags |= (x < bx + border_px + 0.5) | (y < by + border_px + 0.5) | (x > bx + bw - 0.5 - border_px) | (y > by + bh - 0.5 - border_px)
    return flags


def mask_contour(
    mask: np.ndarray,
    n_points: int = 200,
    occluders: np.ndarray | None = None,
    box: tuple[float, float, float, float] | None = None,
    border_px: float = 1.5,
    occluder_radius_px: float = OCCLUDER_RADIUS_PX,
) -> Contour:
    """Image-side contour: the outer boundary of the largest region of ``mask`` (H, W).

    Args:
        mask: the object's visible mask.
        n_points: number of evenly spaced points.
        occluders: (H, W) bool of pixels that belong to something in front (other objects); boundary
            points within ``occluder_radius_px`` of it are flagged occluded.
        box: ``(x, y, w, h)`` region the mask was cut to; points within ``border_px`` of its border
            are flagged occluded (the object may continue past it). The image border always counts.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise FineposeError(f"mask must be 2-D (H, W), got shape {mask.shape}")
    boundary = _oriented(_outer_boundary(mask, "mask"))
    (pts,) = resample_closed(boundary + 0.5, n_points)
    occl = border_flags(pts, mask.shape, box, border_px)
    if occluders is not None:
        occl |= pixel_values(hidden_region(occluders, mask, occluder_radius_px), pts)
    return Contour(points=pts, tangents=tangent_angles(pts, 2), occluded=occl)


def pixel_values(grid: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of an (H, W) array at image points ``uv`` (N, 2) px; False / 0 off the image."""
    ij = np.floor(uv).astype(int)
    H, W = grid.shape
    inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < W) & (ij[:, 1] < H)
    out = np.zeros(len(uv), grid.dtype)
    out[inside] = grid[ij[inside, 1], ij[inside, 0]]
    return out


def hidden_region(occluders: np.ndarray, mask: np.ndarray, radius_px: float = OCCLUDER_RADIUS_PX) -> np.ndarray:
    """(H, W) bool: where an object may lie hidden under other things seen in the image
    (``occluders``, e.g. the other objects' visible masks) — those pixels outside the object's
    ``mask``, grown by ``radius_px``; its outline there is flagged occluded (:func:`mask_contour`)."""
    import cv2

    other = np.asarray(occluders, bool) & ~np.asarray(mask, bool)
    if not other.any():
        return other
    dist = cv2.distanceTransform(np.where(other, 0, 255).astype(np.uint8), cv2.DIST_L2, 5)
    return dist <= radius_px


def model_contour(
    renderer: Renderer,
    camera: Camera,
    model: ObjectModel,
    pose: Pose,
    n_points: int = 200,
) -> Contour:
    """The model's silhouette contour at ``pose``: the outer boundary of its render (whole, even
    where it leaves the image), resampled to ``n_points`` with tangent angles and the model-frame 3D
    point behind every contour point (back-projected from the rendered depth).

    Points outside the image are flagged ``occluded`` (no image evidence can exist there)."""
    res, offset = renderer.render_window(camera, model, pose)
    return contour_from_render(res, offset, camera, pose, n_points, model.name)


def contour_from_render(res, offset: tuple[int, int], camera: Camera, pose: Pose, n_points: int, name: str = "model") -> Contour:
    """:func:`model_contour` from a window render ``res`` whose top-left pixel is ``offset``."""
    x0, y0 = offset
    if not np.any(res.mask):
        raise FineposeError(f"model {name}: projects to nothing at this pose (behind the camera or outside the view)")
    boundary = _oriented(_outer_boundary(res.mask > 0, f"model {name}"))
    z = res.depth[boundary[:, 1], boundary[:, 0]].astype(np.float64)
    uv = boundary + np.array([x0, y0]) + 0.5
    p_cam = backproject(uv, z, camera.K)
    p_model = (p_cam - pose.t) @ pose.R  # R^T (p - t), row-wise
    pts, p3 = resample_closed(uv, n_points, p_model)
    x, y = pts[:, 0], pts[:, 1]
    outside = (x < 0.5) | (y < 0.5) | (x > camera.width - 0.5) | (y > camera.height - 0.5)
    return Contour(points=pts, tangents=tangent_angles(pts, 2), occluded=outside, points_3d=p3)


def occluding_edges(model: ObjectModel, pose: Pose) -> np.ndarray:
    """Analytic silhouette generators (the thesis's eq. 3.1 on faces): mesh edges between a face
    turned towards the camera and one turned away, plus open boundary edges.

    Returns (E, 2, 3) model-frame edge endpoints (mm)."""
    v = model.vertices.astype(np.float64)
    f = model.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    cam_centre = pose.camera_center_model
    facing = np.einsum("ij,ij->i", n, cam_centre - v[f[:, 0]]) > 0
    # Undirected edges with the faces on either side.
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    face_of = np.tile(np.arange(len(f)), 3)
    e_sorted = np.sort(e, axis=1)
    order = np.lexsort((e_sorted[:, 1], e_sorted[:, 0]))
    es, fo = e_sorted[order], face_of[order]
    same_as_next = np.all(es[1:] == es[:-1], axis=1)
    # Pairs: edge k and k+1 equal. Silhouette where the two faces disagree.
    pair_idx = np.nonzero(same_as_next)[0]
    disagree = facing[fo[pair_idx]] != facing[fo[pair_idx + 1]]
    sil = es[pair_idx[disagree]]
    # Boundary edges: appear once.
    first = np.concatenate([[True], ~same_as_next])
    last = np.concatenate([~same_as_next, [True]])
    single = first & last
    bnd = es[single]
    edges = np.concatenate([sil, bnd])
    return np.stack([v[edges[:, 0]], v[edges[:, 1]]], axis=1)
