import numpy as np
import pytest

from finepose.geometry import Pose
from finepose.models import ObjectModel
from tests.conftest import look_at_pose, model_from_trimesh


def test_box_face_mask_depth_normals_are_analytic(renderer, camera, box_model):
    # Looking along +Z at the box's -Z face (40 mm thick box, centre at 503 mm: face at z = 483).
    import cv2

    pose = look_at_pose(503.0)
    res = renderer.render(camera, [(box_model, pose)], normals=True)
    corners = camera.project(np.array([[-50, -30, 483.0], [50, 30, 483.0]]))
    (u0, v0), (u1, v1) = corners
    expected = np.zeros((480, 640), bool)
    expected[int(np.ceil(v0 - 0.5)):int(np.ceil(v1 - 0.5)), int(np.ceil(u0 - 0.5)):int(np.ceil(u1 - 0.5))] = True
    # With normals the frame is drawn by OpenGL, without by the CPU rasteriser: both exact.
    for out in (res, renderer.render(camera, [(box_model, pose)])):
        mask = out.mask == 1
        assert np.sum(mask ^ expected) == 0
        np.testing.assert_allclose(out.depth[mask], 483.0, atol=1e-3)
        assert np.all(out.depth[~mask] == 0)
    mask = res.mask == 1
    interior = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    np.testing.assert_allclose(res.normals[interior], np.tile([0, 0, -1.0], (interior.sum(), 1)), atol=1e-5)


def test_pixel_convention_point_lands_in_floor_pixel(renderer, camera, box_model):
    # A tiny box whose projection covers a single known pixel.
    tiny = model_from_trimesh(__import__("trimesh").creation.box(extents=(0.2, 0.2, 0.2)))
    target = np.array([123.5, 77.5])  # centre of pixel (123, 77)
    p = np.append((target - [camera.cx, camera.cy]) / camera.fx * 1000.0, 1000.0)
    res = renderer.render(camera, [(tiny, Pose(np.eye(3), p))])
    ys, xs = np.nonzero(res.mask)
    assert list(zip(xs, ys)) == [(123, 77)]


def test_mutual_occlusion(renderer, camera, box_model, sphere_model):
    far = look_at_pose(800.0)
    near = look_at_pose(400.0, offset_xy=(20.0, 0.0))
    res = renderer.render(camera, [(box_model, far), (sphere_model, near)])
    centre = camera.project(np.array([[20.0, 0.0, 400.0]]))[0].astype(int)
    assert res.mask[centre[1], centre[0]] == 2
    assert res.depth[centre[1], centre[0]] == pytest.approx(350.0, abs=0.5)
    alone = renderer.render(camera, [(box_model, far)])
    # The box shows wherever the sphere is not in front of it.
    assert np.all((res.mask == 1) <= (alone.mask == 1))
    assert (res.mask == 1).sum() < (alone.mask == 1).sum()


def test_padding_renders_silhouettes_leaving_the_image(renderer, camera, sphere_model):
    pose = look_at_pose(500.0, offset_xy=(-290.0, 0.0))  # centre projects to u = -28: mostly outside
    inside = renderer.render(camera, [(sphere_model, pose)]).mask > 0
    big, (ox, oy) = camera.padded(3)
    whole = renderer.render(big, [(sphere_model, pose)]).mask > 0
    assert whole.sum() > 2 * inside.sum()
    np.testing.assert_array_equal(whole[oy:oy + 480, ox:ox + 640], inside)
    win, (x0, y0) = renderer.render_window(camera, sphere_model, pose)
    assert (win.mask > 0).sum() == whole.sum()
    assert x0 < 0


def test_window_render_equals_full_render(renderer, lmo_dataset, lmo_models):
    im = next(lmo_dataset.images())
    g = im.gt[3]
    full = renderer.render(im.camera, [(lmo_models[g.obj_id], g.pose)])
    win, (x0, y0) = renderer.render_window(im.camera, lmo_models[g.obj_id], g.pose)
    h, w = win.mask.shape
    np.testing.assert_array_equal(full.mask[y0:y0 + h, x0:x0 + w], win.mask)
    np.testing.assert_allclose(full.depth[y0:y0 + h, x0:x0 + w], win.depth, atol=1e-2)
    assert full.mask.sum() == win.mask.sum()


def test_colours_and_textures(renderer, camera, box_model, ycb_root):
    n = len(box_model.vertices)
    red = ObjectModel(1, "red", box_model.vertices, box_model.faces, box_model.vertex_normals,
                      vertex_colors=np.tile([1.0, 0.0, 0.0], (n, 1)))
    res = renderer.render(camera, [(red, look_at_pose(500.0))], rgb=True, ambient=1.0)
    inside = res.mask > 0
    np.testing.assert_array_equal(res.rgb[inside][:, 0], 255)
    assert res.rgb[inside][:, 1:].max() == 0
    assert res.rgb[~inside].max() == 0

    from finepose.models import load_models

    banana = load_models(ycb_root, scale=1000.0, obj_ids=[1])[1]
    pose = Pose.from_rotvec([np.pi / 2, 0, 0], [0, 0, 500.0])
    shaded = renderer.render(camera, [(banana, pose)], rgb=True, ambient=1.0)
    colours = shaded.rgb[shaded.mask > 0].astype(float)
    # A banana is yellow: red and green well above blue.
    assert colours[:, 0].mean() > colours[:, 2].mean() + 40 and colours[:, 1].mean() > colours[:, 2].mean() + 40


def test_many_poses_reuse_uploaded_meshes(renderer, camera, lmo_models):
    m = lmo_models[1]
    before = len(renderer._meshes)
    counts = []
    for k in range(20):
        pose = Pose.from_rotvec([0.1 * k, 0.2, 0.0], [0, 0, 600.0 + 10 * k])
        counts.append((renderer.render(camera, [(m, pose)], normals=True).mask > 0).sum())  # normals: drawn by GL
    assert len(renderer._meshes) <= before + 1
    assert counts[0] > counts[-1] > 0  # farther away: smaller


def test_no_egl_gives_a_clear_error(monkeypatch):
    import moderngl

    from finepose import RenderError
    from finepose.render import Renderer

    def fail(**kw):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_context", fail)
    with pytest.raises(RenderError, match="EGL"):
        Renderer()


def test_two_renderers_in_one_process_do_not_mix(camera, sphere_model, box_model):
    from finepose.render import Renderer

    a = Renderer()
    first = a.render(camera, [(sphere_model, look_at_pose(500.0))], rgb=True).mask  # rgb: drawn by GL
    b = Renderer()
    b.render(camera, [(box_model, look_at_pose(300.0))], rgb=True)
    again = a.render(camera, [(sphere_model, look_at_pose(500.0))], rgb=True).mask
    np.testing.assert_array_equal(first, again)
    assert first.sum() > 0


def test_silhouette_window_from_hull_equals_window_of_all_vertices(camera, lmo_models):
    from finepose.render.renderer import points_window, silhouette_window

    rng = np.random.default_rng(3)
    for model in lmo_models.values():
        proxy = model.proxy()
        assert 4 <= len(proxy.hull_vertices) < len(proxy.vertices)
        for _ in range(20):
            pose = look_at_pose(rng.uniform(150, 1500), rng.normal(size=3) * 2.0, rng.normal(size=2) * 150)
            for m in (model, proxy):
                assert silhouette_window(camera, m, pose, 10.0, 1) == points_window(camera, pose.apply(m.vertices), 10.0, 1)
    # Near the camera (part of the model behind the near plane) the 3x canvas, as before.
    close = look_at_pose(20.0)
    m = next(iter(lmo_models.values()))
    assert silhouette_window(camera, m, close) == (-640, -480, 1280, 960)


def test_hull_of_a_flat_mesh_is_every_vertex():
    square = ObjectModel(1, "square", np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float),
                         np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0.0, 0.0, 1.0], (4, 1)))
    assert len(square.hull_vertices) == 4


def test_cpu_rasteriser_gives_the_gl_pixels(renderer, camera, lmo_models, box_model, sphere_model):
    # Geometry-only renders are scan-converted on the CPU; OpenGL (llvmpipe) draws the rest. Both
    # snap vertices to 1/256 px and sample pixel centres, so the silhouettes agree pixel for pixel.
    from scipy.spatial.transform import Rotation

    from finepose.render.raster import rasterize

    rng = np.random.default_rng(5)
    mismatched, covered = 0, 0
    for k, model in enumerate(list(lmo_models.values())[:4]):
        for m in (model, model.proxy()):
            pose = Pose(Rotation.random(random_state=k).as_matrix(), np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(400, 1000)]))
            win, (x0, y0) = renderer.render_window(camera, m, pose, normals=True)
            cam = camera.window(x0, y0, win.mask.shape[1], win.mask.shape[0])
            depth, ids = rasterize(cam, [(m, pose)])
            mismatched += int(np.sum((ids > 0) != (win.mask > 0)))
            covered += int(np.sum(win.mask > 0))
            both = (ids > 0) & (win.mask > 0)
            assert np.median(np.abs(depth[both] - win.depth[both])) < 0.01
            assert np.all(depth[ids == 0] == 0)
    assert covered > 10_000 and mismatched <= 1e-4 * covered
    # Mutual occlusion: the nearer object's id and depth where they overlap.
    objs = [(box_model, look_at_pose(800.0)), (sphere_model, look_at_pose(400.0, offset_xy=(20.0, 0.0)))]
    gl = renderer.render(camera, objs, normals=True)
    depth, ids = rasterize(camera, objs)
    np.testing.assert_array_equal(ids, gl.mask)
    np.testing.assert_allclose(depth, gl.depth, atol=0.05)


def test_objects_crossing_the_near_plane_are_clipped_by_gl(renderer, camera, box_model):
    # A box reaching behind the near plane cannot be projected vertex by vertex: OpenGL clips it.
    pose = look_at_pose(20.0)
    assert not renderer._unclipped([(box_model, pose)])
    res = renderer.render(camera, [(box_model, pose)])
    assert (res.mask > 0).sum() > 0.5 * res.mask.size
    assert renderer._unclipped([(box_model, look_at_pose(500.0))])
