"""Offscreen renderer: instance mask, depth, normals, shaded RGB. Shaded frames (normals, colour)
are drawn by OpenGL (moderngl, headless EGL); mask and depth alone, the silhouettes that LM-ICP
and the restarts ask for by the thousand, are scan-converted on the CPU with the same pixel rules
(:mod:`finepose.render.raster`).

Projection is the pinhole ``u = fx x/z + s y/z + cx`` with BOP's pixel convention: pixel ``(i, j)``
spans ``[i, i+1) x [j, j+1)``, so its centre is at ``(i + 0.5, j + 0.5)`` and a point at ``u`` lands
in pixel ``floor(u)``. This reproduces the BOP toolkit's renders (and LM-O's ``scene_gt_info``)
exactly. Image row 0 is the top row of every returned array. Meshes are uploaded once per renderer and reused for any number of
poses and cameras.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from finepose.errors import RenderError
from finepose.geometry.camera import Camera
from finepose.geometry.pose import Pose
from finepose.models.object_model import ObjectModel

_VERTEX_SHADER = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform mat3 K;
uniform vec2 size;
uniform vec2 near_far;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out float v_z;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec3 p = R * in_pos + t;
    float n = near_far.x, f = near_far.y;
    // Pixel column i spans u in [i, i + 1): NDC x = 2 u / W - 1 (likewise rows, row 0 first in memory).
    float cx = K[2][0], cy = K[2][1];
    float x = (2.0 * (K[0][0] * p.x + K[1][0] * p.y + cx * p.z)) / size.x - p.z;
    float y = (2.0 * (K[1][1] * p.y + cy * p.z)) / size.y - p.z;
    float z = p.z * (f + n) / (f - n) - 2.0 * f * n / (f - n);
    gl_Position = vec4(x, y, z, p.z);
    v_z = p.z;
    v_normal = R * in_normal;
    v_color = in_color;
    v_uv = in_uv;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform float instance_id;
uniform int color_mode;       // 0: flat base colour, 1: vertex colours, 2: texture
uniform vec3 base_color;
uniform vec3 light_dir;       // camera frame, pointing from the light into the scene
uniform float ambient;
uniform sampler2D tex;
in float v_z;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec2 out_depth_id;
#ifdef FULL
layout(location = 1) out vec4 out_normal;
layout(location = 2) out vec4 out_rgb;
#endif
void main() {
    out_depth_id = vec2(v_z, instance_id);
#ifdef FULL
    vec3 n = normalize(v_normal);
    out_normal = vec4(n, 1.0);
    vec3 albedo = base_color;
    if (color_mode == 1) albedo = v_color;
    if (color_mode == 2) albedo = texture(tex, v_uv).rgb;
    // Two-sided Lambert: scanned meshes have inconsistent winding and open borders.
    float diffuse = abs(dot(n, -normalize(light_dir)));
    out_rgb = vec4(albedo * (ambient + (1.0 - ambient) * diffuse), 1.0);
#endif
}
"""


@dataclass
class RenderResult:
    """Rendered images for one camera; arrays are (H, W[, C]) with row 0 at the top.

    Attributes:
        mask: int32 instance ids: 0 for background, ``i + 1`` where object ``i`` of the list is in front.
        depth: float32 z in mm of the front surface, 0 for background.
        normals: float32 (H, W, 3) unit camera-frame normals, zeros for background (if requested).
        rgb: uint8 (H, W, 3) shaded colour image on black (if requested).
    """

    mask: np.ndarray
    depth: np.ndarray
    normals: np.ndarray | None = None
    rgb: np.ndarray | None = None


class _GpuMesh:
    def __init__(self, ctx, model: ObjectModel):
        n = len(model.vertices)
        colors = model.vertex_colors if model.vertex_colors is not None else np.zeros((n, 3), np.float32)
        uv = model.uv if model.uv is not None else np.zeros((n, 2), np.float32)
        data = np.hstack([model.vertices, model.vertex_normals, colors, uv]).astype(np.float32)
        self.vbo = ctx.buffer(np.ascontiguousarray(data).tobytes())
        self.ibo = ctx.buffer(np.ascontiguousarray(model.faces, dtype=np.int32).tobytes())
        self.texture = None
        if model.texture is not None and model.uv is not None:
            img = np.ascontiguousarray(model.texture[::-1])  # GL textures start at the bottom row
            self.texture = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
            self.texture.build_mipmaps()
        self.color_mode = 2 if self.texture is not None else (1 if model.vertex_colors is not None else 0)
        self.vaos: dict[str, object] = {}

    def vao(self, ctx, key: str, program):
        if key not in self.vaos:
            # The geometry-only program has no use for normals, colours or uvs: skip their 32 bytes.
            layout = [(self.vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")]
            if key == "geom":
                layout = [(self.vbo, "3f 32x", "in_pos")]
            self.vaos[key] = ctx.vertex_array(program, layout, index_buffer=self.ibo, index_element_size=4)
        return self.vaos[key]

    def release(self) -> None:
        for v in self.vaos.values():
            v.release()
        self.vbo.release()
        self.ibo.release()
        if self.texture is not None:
            self.texture.release()


class Renderer:
    """Headless OpenGL renderer; create one per process and reuse it.

    Args:
        near_mm, far_mm: clipping range of the depth buffer.
    """

    def __init__(self, near_mm: float = 10.0, far_mm: float = 100_000.0):
        try:
            import moderngl

            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as exc:
            raise RenderError(
                "cannot create a headless OpenGL context through EGL "
                f"({type(exc).__name__}: {exc}); install Mesa's EGL (e.g. apt-get install libegl1 libgl1-mesa-dri)"
            ) from None
        global _current
        _current = self  # creating a standalone context makes it current
        self.near_far = (float(near_mm), float(far_mm))
        self._programs = {
            "geom": self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER),
            "full": self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER.replace("#version 330", "#version 330\n#define FULL", 1)),
        }
        self._meshes: dict[int, tuple[weakref.ref, _GpuMesh]] = {}
        self._fbos: dict[str, object] = {}

    # ---------------------------------------------------------------- resources
    def _mesh(self, model: ObjectModel) -> _GpuMesh:
        key = id(model)
        entry = self._meshes.get(key)
        if entry is not None and entry[0]() is model:
            return entry[1]
        if entry is not None:  # id reused by a new object: drop the stale upload
            entry[1].release()
        mesh = _GpuMesh(self.ctx, model)
        self._meshes[key] = (weakref.ref(model), mesh)
        return mesh

    def _fbo(self, width: int, height: int, kind: str):
        """A framebuffer of ``kind`` at least ``width`` x ``height``: one per kind, grown (in steps of
        256 px) when a frame needs more and otherwise reused, the frame drawn in its lower-left
        corner. Windows differ in size from render to render, and making a framebuffer for each
        cost a good part of drawing it (measured: colour windows of varying size 3.0 -> 2.4 ms,
        the same pixels)."""
        fbo = self._fbos.get(kind)
        if fbo is None or fbo.size[0] < width or fbo.size[1] < height:
            old = (0, 0) if fbo is None else fbo.size
            size = tuple(max(o, -(-n // 256) * 256) for o, n in zip(old, (width, height)))
            if fbo is not None:
                _release_framebuffer(fbo)
            ctx = self.ctx
            color = [ctx.texture(size, 2, dtype="f4")]
            if kind == "full":
                color += [ctx.texture(size, 4, dtype="f4"), ctx.texture(size, 4, dtype="f1")]
            fbo = ctx.framebuffer(color_attachments=color, depth_attachment=ctx.depth_renderbuffer(size))
            self._fbos[kind] = fbo
        return fbo

    def forget(self, model: ObjectModel) -> None:
        """Free the GPU copy of one model (it is uploaded again if rendered later)."""
        entry = self._meshes.pop(id(model), None)
        if entry is not None:
            self._activate()
            entry[1].release()

    def release(self) -> None:
        """Free GPU memory for every uploaded mesh and framebuffer."""
        self._activate()
        for _, mesh in self._meshes.values():
            mesh.release()
        self._meshes.clear()
        for fbo in self._fbos.values():
            _release_framebuffer(fbo)
        self._fbos.clear()

    # ---------------------------------------------------------------- drawing
    def render(self, camera: Camera, objects: Sequence[tuple[ObjectModel, Pose]], **kwargs) -> RenderResult:
        """Render ``objects`` (model, pose) pairs into one frame with mutual occlusion.

        See :meth:`_render` for the arguments. Mask and depth alone (neither ``normals`` nor ``rgb``)
        are scan-converted on the CPU (:func:`~finepose.render.raster.rasterize`, the same pixels,
        without llvmpipe's fixed cost per draw) when every object lies within the clipping range;
        otherwise the renderer's own GL context is made current for the call, so several renderers
        can live in one process."""
        return self._draw(camera, objects, None, **kwargs)

    def _draw(self, camera: Camera, objects: Sequence[tuple[ObjectModel, Pose]], unclipped: bool | None,
              **kwargs) -> RenderResult:
        """:meth:`render`, told whether every object lies within the clipping range (None: not yet
        known, checked only for a geometry-only frame)."""
        geometry_only = not (kwargs.get("normals") or kwargs.get("rgb"))
        if geometry_only and (self._unclipped(objects) if unclipped is None else unclipped):
            from finepose.render.raster import rasterize

            depth, mask = rasterize(camera, objects)
            return RenderResult(mask=mask, depth=depth)
        self._activate()
        return self._render(camera, objects, **kwargs)

    def _in_range(self, points_cam: np.ndarray) -> bool:
        """Whether camera-frame points (N, 3) all lie between the near and far planes."""
        z = points_cam[:, 2]
        return bool(z.min() > self.near_far[0] and z.max() < self.near_far[1])

    def _unclipped(self, objects: Sequence[tuple[ObjectModel, Pose]]) -> bool:
        """Whether every object lies wholly between the near and far planes (nothing to clip)."""
        return all(self._in_range(pose.apply(model.hull_vertices)) for model, pose in objects)

    def _activate(self) -> None:
        # Making a context current costs about a millisecond on llvmpipe: only switch when another
        # renderer of this process drew last.
        global _current
        if _current is not self:
            self.ctx.mglo.__enter__()
            _current = self

    def _render(
        self,
        camera: Camera,
        objects: Sequence[tuple[ObjectModel, Pose]],
        normals: bool = False,
        rgb: bool = False,
        light_dir: Sequence[float] = (0.3, 0.4, 1.0),
        ambient: float = 0.35,
        base_color: Sequence[float] = (0.7, 0.7, 0.7),
        colors: Sequence[Sequence[float] | None] | None = None,
    ) -> RenderResult:
        """Draw ``objects`` (model, pose) pairs into one frame with mutual occlusion.

        Args:
            camera: intrinsics and output size.
            objects: list of ``(model, pose)``; instance ``i`` gets id ``i + 1`` in ``mask``.
            normals, rgb: also return camera-frame normals / a shaded colour image.
            light_dir: direction the light travels, camera frame (default: from behind the camera,
                upper left).
            ambient: ambient share of the shading (0..1).
            base_color: albedo (RGB 0..1) of models with neither vertex colours nor texture.
            colors: per object, a flat albedo (RGB 0..1) that replaces its own colours, or None.
        """
        kind = "full" if (normals or rgb) else "geom"
        prog = self._programs[kind]
        fbo = self._fbo(camera.width, camera.height, kind)
        fbo.use()
        ctx = self.ctx
        view = (0, 0, camera.width, camera.height)
        ctx.viewport = view
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=view)
        prog["K"].write(np.asarray(camera.K, dtype=np.float32).T.tobytes())  # GLSL mat3 is column-major
        prog["size"].value = (float(camera.width), float(camera.height))
        prog["near_far"].value = self.near_far
        if kind == "full":
            prog["light_dir"].value = tuple(float(x) for x in light_dir)
            prog["ambient"].value = float(ambient)
            prog["base_color"].value = tuple(float(x) for x in base_color)
        for i, (model, pose) in enumerate(objects):
            mesh = self._mesh(model)
            prog["R"].write(np.asarray(pose.R, dtype=np.float32).T.tobytes())
            prog["t"].value = tuple(float(x) for x in pose.t)
            prog["instance_id"].value = float(i + 1)
            if kind == "full":
                flat = colors[i] if colors is not None else None
                prog["color_mode"].value = 0 if flat is not None else mesh.color_mode
                prog["base_color"].value = tuple(float(x) for x in (flat if flat is not None else base_color))
                if flat is None and mesh.texture is not None:
                    mesh.texture.use(location=0)
                    prog["tex"].value = 0
            mesh.vao(ctx, kind, prog).render()

        h, w = camera.height, camera.width
        di = np.frombuffer(fbo.read(viewport=view, attachment=0, components=2, dtype="f4"), dtype=np.float32).reshape(h, w, 2)
        depth = np.ascontiguousarray(di[..., 0])
        mask = di[..., 1].astype(np.int32)
        out = RenderResult(mask=mask, depth=depth)
        if normals:
            nb = np.frombuffer(fbo.read(viewport=view, attachment=1, components=4, dtype="f4"), dtype=np.float32).reshape(h, w, 4)
            out.normals = np.ascontiguousarray(nb[..., :3])
        if rgb:
            cb = np.frombuffer(fbo.read(viewport=view, attachment=2, components=4, dtype="f1"), dtype=np.uint8).reshape(h, w, 4)
            out.rgb = np.ascontiguousarray(cb[..., :3])
        return out

    def render_window(
        self,
        camera: Camera,
        model: ObjectModel,
        pose: Pose,
        margin_px: int = 2,
        bounds: tuple[int, int, int, int] | None = None,
        **kwargs,
    ) -> tuple[RenderResult, tuple[int, int]]:
        """Render one model on the smallest pixel window of ``camera`` that holds its whole silhouette.

        The window is found from the projected vertices, so it may reach past the image (nothing is
        cut off) and costs only what the silhouette covers. ``bounds = (x0, y0, x1, y1)`` limits it
        (the BOP toolkit's 3x canvas, for example). Returns the render and the window's top-left
        pixel ``(x0, y0)`` in image coordinates; window pixel ``(u, v)`` is image pixel
        ``(u + x0, v + y0)``. Extra keyword arguments go to :meth:`render`."""
        hull_cam = pose.apply(model.hull_vertices)  # the window and the clipping check both need it
        x0, y0, x1, y1 = points_window(camera, hull_cam, self.near_far[0], margin_px)
        if bounds is not None:
            x0, y0 = max(x0, bounds[0]), max(y0, bounds[1])
            x1, y1 = min(x1, bounds[2]), min(y1, bounds[3])
        if x1 <= x0 or y1 <= y0:
            empty = RenderResult(mask=np.zeros((1, 1), np.int32), depth=np.zeros((1, 1), np.float32))
            return empty, (0, 0)
        win = camera.window(x0, y0, x1 - x0, y1 - y0)
        return self._draw(win, [(model, pose)], self._in_range(hull_cam), **kwargs), (x0, y0)

    def render_mask(self, camera: Camera, model: ObjectModel, pose: Pose) -> np.ndarray:
        """Boolean silhouette (H, W) of one model."""
        return self.render(camera, [(model, pose)]).mask > 0

    def render_depth(self, camera: Camera, model: ObjectModel, pose: Pose) -> np.ndarray:
        """Depth (H, W) in mm of one model, 0 where it is absent."""
        return self.render(camera, [(model, pose)]).depth


def _release_framebuffer(fbo) -> None:
    """Free a framebuffer and its attachments (releasing the framebuffer alone keeps them)."""
    for a in fbo.color_attachments:
        a.release()
    fbo.depth_attachment.release()
    fbo.release()


def silhouette_window(
    camera: Camera, model: ObjectModel, pose: Pose, near_mm: float = 10.0, margin_px: int = 2
) -> tuple[int, int, int, int]:
    """Pixel window ``(x0, y0, x1, y1)`` (x1, y1 exclusive) holding the model's whole silhouette.

    Falls back to a 3x canvas around the image when part of the model is behind the near plane
    (its projection is then unbounded). Only the hull's vertices are projected (the same window,
    for a tenth of the work)."""
    return points_window(camera, pose.apply(model.hull_vertices), near_mm, margin_px)


def points_window(camera: Camera, points_cam: np.ndarray, near_mm: float = 10.0, margin_px: int = 2) -> tuple[int, int, int, int]:
    """:func:`silhouette_window` of camera-frame points ``points_cam`` (N, 3) mm (a mesh's vertices,
    or several meshes')."""
    if points_cam[:, 2].min() <= near_mm:
        return -camera.width, -camera.height, 2 * camera.width, 2 * camera.height
    uv = camera.project(points_cam)
    lo = np.floor(uv.min(axis=0)).astype(int) - margin_px
    hi = np.ceil(uv.max(axis=0)).astype(int) + margin_px + 1
    # A window larger than a 3x canvas would be a huge render for a model filling the view.
    lo = np.maximum(lo, [-camera.width, -camera.height])
    hi = np.minimum(hi, [2 * camera.width, 2 * camera.height])
    return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])


_default: Renderer | None = None
_current: Renderer | None = None  # the renderer whose GL context is current in this process


def default_renderer() -> Renderer:
    """The process-wide renderer (created on first use)."""
    global _default
    if _default is None:
        _default = Renderer()
    return _default
