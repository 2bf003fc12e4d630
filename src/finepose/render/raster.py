"""Depth and instance-id rasterisation on the CPU (numba), for geometry-only renders.

A silhouette is the renderer's most frequent request (LM-ICP re-renders the model at every
iteration, the restarts score dozens of poses by IoU): on Mesa's llvmpipe each one costs ~1.9 ms
whatever its size, most of it submitting the draw and waiting to read the framebuffer back, while
a 3000-face proxy covers only a few thousand pixels. Scan-converting it here takes a tenth of that.

The rules are the OpenGL renderer's (:mod:`finepose.render.renderer`), so both give the same
pixels: BOP's pixel convention (pixel ``(i, j)`` spans ``[i, i+1) x [j, j+1)``, sampled at its
centre), vertices snapped to 1/256 px as llvmpipe's rasteriser snaps them, exact integer edge
functions with a top-left rule for centres on an edge, both windings drawn, the nearest surface
kept, its z interpolated perspective-correctly (``1 / z`` is linear across the screen).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.jit import compiled
from finepose.models.object_model import ObjectModel

SUBPIXEL_BITS = 8  # llvmpipe's FIXED_ORDER: vertex positions snap to 1/256 px


@compiled
def _rasterize_into(verts: np.ndarray, faces: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                    instance_id: int, depth: np.ndarray, ids: np.ndarray) -> None:
    """Draw one mesh (vertices (N, 3) model frame, faces (F, 3)) at pose ``R, t`` into ``depth``
    (H, W) float64 (inf where empty) and ``ids`` (H, W) int32, keeping the nearer surface."""
    H, W = depth.shape
    n = verts.shape[0]
    one = 1 << SUBPIXEL_BITS
    half = one >> 1
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    X = np.empty(n, np.int64)
    Y = np.empty(n, np.int64)
    inv_z = np.empty(n, np.float64)
    for i in range(n):
        px = R[0, 0] * verts[i, 0] + R[0, 1] * verts[i, 1] + R[0, 2] * verts[i, 2] + t[0]
        py = R[1, 0] * verts[i, 0] + R[1, 1] * verts[i, 1] + R[1, 2] * verts[i, 2] + t[1]
        pz = R[2, 0] * verts[i, 0] + R[2, 1] * verts[i, 1] + R[2, 2] * verts[i, 2] + t[2]
        u = (fx * px + s * py) / pz + cx
        v = fy * py / pz + cy
        X[i] = np.int64(np.floor(u * one + 0.5))
        Y[i] = np.int64(np.floor(v * one + 0.5))
        inv_z[i] = 1.0 / pz
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, bx, by, cx_, cy_ = X[a], Y[a], X[b], Y[b], X[c], Y[c]
        area = (bx - ax) * (cy_ - ay) - (by - ay) * (cx_ - ax)
        if area == 0:
            continue
        if area < 0:  # both windings are drawn: order every triangle the same way round
            b, c = c, b
            bx, by, cx_, cy_ = cx_, cy_, bx, by
            area = -area
        # Pixel centres (i + 1/2) inside the triangle's bounding box, clipped to the frame.
        lo_x = max(0, (min(ax, bx, cx_) - half + one - 1) // one)
        hi_x = min(W - 1, (max(ax, bx, cx_) - half) // one)
        lo_y = max(0, (min(ay, by, cy_) - half + one - 1) // one)
        hi_y = min(H - 1, (max(ay, by, cy_) - half) // one)
        if lo_x > hi_x or lo_y > hi_y:
            continue
        # w_k(P): twice the area of P and the edge opposite vertex k, > 0 inside. A centre exactly on
        # an edge belongs to the triangle for a top or left edge only (bias 0), else bias -1.
        e0a, e0b = by - cy_, cx_ - bx  # edge b -> c
        e1a, e1b = cy_ - ay, ax - cx_  # edge c -> a
        e2a, e2b = ay - by, bx - ax    # edge a -> b
        bias0 = 0 if (e0a > 0 or (e0a == 0 and e0b > 0)) else -1
        bias1 = 0 if (e1a > 0 or (e1a == 0 and e1b > 0)) else -1
        bias2 = 0 if (e2a > 0 or (e2a == 0 and e2b > 0)) else -1
        step0, step1, step2 = e0a * one, e1a * one, e2a * one  # w_k's change one pixel to the right
        za, zb, zc = inv_z[a], inv_z[b], inv_z[c]
        inv_area = 1.0 / area
        for yi in range(lo_y, hi_y + 1):
            py = yi * one + half
            px0 = lo_x * one + half
            w0 = (bx - px0) * (cy_ - py) - (by - py) * (cx_ - px0)
            w1 = (cx_ - px0) * (ay - py) - (cy_ - py) * (ax - px0)
            w2 = (ax - px0) * (by - py) - (ay - py) * (bx - px0)
            for xi in range(lo_x, hi_x + 1):
                if w0 + bias0 >= 0 and w1 + bias1 >= 0 and w2 + bias2 >= 0:
                    iz = (w0 * za + w1 * zb + w2 * zc) * inv_area
                    if iz > 0.0:
                        z = 1.0 / iz
                        if z < depth[yi, xi]:
                            depth[yi, xi] = z
                            ids[yi, xi] = instance_id
                w0 += step0
                w1 += step1
                w2 += step2
    return None


def rasterize(camera: Camera, objects: Sequence[tuple[ObjectModel, Pose]]) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float32 mm (0 where empty) and instance ids (H, W) int32 (object ``i`` of
    ``objects`` is ``i + 1``, 0 background) of ``objects`` (model, pose) pairs seen by ``camera``.
    Every vertex must lie in front of the camera (z > 0)."""
    depth = np.full((camera.height, camera.width), np.inf)
    ids = np.zeros((camera.height, camera.width), np.int32)
    # Fresh writable copies of the small arrays (a Pose's are read-only): numba compiles one
    # specialisation per argument type, read-only flag included.
    K = np.array(camera.K, np.float64)
    for i, (model, pose) in enumerate(objects):
        # ObjectModel keeps float32 vertices and int32 faces, C-ordered: passed as they are.
        _rasterize_into(model.vertices, model.faces, np.array(pose.R, np.float64), np.array(pose.t, np.float64), K, i + 1,
                        depth, ids)
    depth[ids == 0] = 0.0
    return depth.astype(np.float32), ids
