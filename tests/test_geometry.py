import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from finepose import FineposeError
from finepose.geometry import (
    Camera, Pose, Viewpoint, backproject, icosphere_viewpoints, pose_to_viewpoint, project_points,
    thesis_viewpoints, view_direction, viewpoint_rotation, viewpoint_to_pose,
)

finite = st.floats(-1e3, 1e3, allow_nan=False)
rotvecs = st.tuples(finite, finite, finite).map(lambda v: np.asarray(v) / 1e3 * np.pi)  # |each| <= pi
translations = st.tuples(finite, finite, st.floats(50, 5000)).map(np.asarray)


# ---------------------------------------------------------------- camera
def test_camera_accessors_and_dict_forms(camera):
    assert (camera.fx, camera.fy, camera.cx, camera.cy, camera.size) == (600, 600, 320, 240, (640, 480))
    bop = Camera.from_dict({"fx": 572.4, "fy": 573.5, "cx": 325.2, "cy": 242.0, "width": 640, "height": 480})
    entry = Camera.from_dict({"cam_K": bop.K.reshape(-1).tolist(), "depth_scale": 1.0}, width=640, height=480)
    assert bop == entry
    assert Camera.from_dict(bop.to_dict()) == bop


@pytest.mark.parametrize(
    "K, size, message",
    [
        ([[-500, 0, 320], [0, 500, 240], [0, 0, 1]], (640, 480), "focal lengths must be positive"),
        ([[500, 0, 320], [0, 0, 240], [0, 0, 1]], (640, 480), "focal lengths must be positive"),
        ([[500, 0, 900], [0, 500, 240], [0, 0, 1]], (640, 480), "principal point"),
        ([[500, 0, 320], [0, 500, 240], [1, 0, 1]], (640, 480), "must have the form"),
        ([[500, 0, 320], [0, 500, 240]], (640, 480), "9 entries"),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 1]], (0, 480), "image size"),
        ([[500, 0, float("nan")], [0, 500, 240], [0, 0, 1]], (640, 480), "non-finite"),
    ],
)
def test_camera_rejects_bad_intrinsics(K, size, message):
    with pytest.raises(FineposeError, match=message):
        Camera(np.array(K, dtype=float), *size)


def test_camera_from_dict_missing_fields():
    with pytest.raises(FineposeError, match="missing cy"):
        Camera.from_dict({"fx": 1, "fy": 1, "cx": 1, "width": 4, "height": 4})
    with pytest.raises(FineposeError, match="no image size"):
        Camera.from_dict({"cam_K": [1, 0, 1, 0, 1, 1, 0, 0, 1]})


def test_camera_window_and_padding_shift_pixels(camera):
    p = np.array([[10.0, -20.0, 500.0]])
    uv = camera.project(p)
    win = camera.window(100, 50, 200, 100)
    np.testing.assert_allclose(win.project(p), uv - [100, 50])
    big, (ox, oy) = camera.padded(3)
    assert big.size == (1920, 1440) and (ox, oy) == (640, 480)
    np.testing.assert_allclose(big.project(p), uv + [640, 480])


def test_camera_check_image(camera):
    with pytest.raises(FineposeError, match="does not match"):
        camera.check_image(np.zeros((480, 641, 3)))


@given(st.floats(-300, 300), st.floats(-300, 300), st.floats(100, 3000))
def test_project_backproject_round_trip(x, y, z):
    K = np.array([[572.4, 0.3, 325.2], [0, 573.5, 242.0], [0, 0, 1]])
    p = np.array([[x, y, z]])
    np.testing.assert_allclose(backproject(project_points(p, K), [z], K), p, rtol=1e-9, atol=1e-6)


def test_pixel_rays_point_through_pixels(camera):
    uv = np.array([[0.0, 0.0], [320.0, 240.0], [639.5, 479.5]])
    rays = camera.pixel_rays(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    np.testing.assert_allclose(camera.project(rays * 700.0), uv, atol=1e-9)


# ---------------------------------------------------------------- pose
@given(rotvecs, translations)
def test_pose_conversions_round_trip(rv, t):
    p = Pose.from_rotvec(rv, t)
    assert Pose.from_matrix(p.matrix).allclose(p)
    assert Pose.from_rotvec(p.rotvec, p.t).allclose(p)
    assert Pose.from_quat(p.quat, p.t).allclose(p)
    assert Pose.from_dict(p.to_dict()).allclose(p)
    assert Pose.from_dict(p.to_bop()).allclose(p)
    assert p.quat[3] >= 0


@given(rotvecs, translations, rotvecs, translations)
def test_pose_compose_and_inverse(rv1, t1, rv2, t2):
    a, b = Pose.from_rotvec(rv1, t1), Pose.from_rotvec(rv2, t2)
    pts = np.array([[1.0, 2.0, 3.0], [-40.0, 5.0, 60.0]])
    np.testing.assert_allclose((a @ b).apply(pts), a.apply(b.apply(pts)), atol=1e-8)
    assert (a @ a.inverse()).allclose(Pose.identity(), atol_t_mm=1e-8)
    np.testing.assert_allclose(a.inverse().apply(a.apply(pts)), pts, atol=1e-8)
    np.testing.assert_allclose((a @ b).matrix, a.matrix @ b.matrix, atol=1e-9)


@pytest.mark.parametrize(
    "R, message",
    [
        (np.eye(3) * 2.0, "not a rotation"),
        (np.diag([1.0, 1.0, -1.0]), "reflection"),
        (np.ones(8), "9 entries"),
        ([[1, 0, 0], [0, 1, 0], [0, 0, float("inf")]], "non-finite"),
    ],
)
def test_pose_rejects_non_rotations(R, message):
    with pytest.raises(FineposeError, match=message):
        Pose(R, [0, 0, 100])


def test_pose_snaps_near_rotations():
    R = Rotation.from_rotvec([0.2, -0.1, 0.5]).as_matrix() + 1e-4
    p = Pose(R, [0, 0, 1])
    np.testing.assert_allclose(p.R.T @ p.R, np.eye(3), atol=1e-12)


# ---------------------------------------------------------------- viewpoints
def test_viewpoint_conventions():
    # From +X at elevation 0 the camera looks along -X with model +Z up in the image (-y).
    R = viewpoint_rotation(0.0, 0.0, 0.0)
    np.testing.assert_allclose(R @ [-1, 0, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    # Azimuth 90 puts the camera on +Y.
    p = viewpoint_to_pose(Viewpoint(90.0, 0.0, 0.0, 500.0))
    np.testing.assert_allclose(p.camera_center_model, [0, 500, 0], atol=1e-9)
    # The top view looks straight down.
    top = viewpoint_to_pose(Viewpoint(0.0, 90.0, 0.0, 800.0))
    np.testing.assert_allclose(top.camera_center_model, [0, 0, 800], atol=1e-9)
    # Positive roll turns image content from +x towards +y.
    R_roll = viewpoint_rotation(0.0, 0.0, 90.0)
    np.testing.assert_allclose(R_roll @ np.linalg.inv(R) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@given(st.floats(0, 359.9), st.floats(-85, 85), st.floats(-179, 179), st.floats(100, 3000))
@settings(max_examples=200, deadline=None)
def test_viewpoint_round_trip(az, el, roll, d):
    vp = Viewpoint(az, el, roll, d)
    back = pose_to_viewpoint(viewpoint_to_pose(vp))
    assert abs((back.azimuth_deg - az + 180) % 360 - 180) < 1e-6
    assert abs(back.elevation_deg - el) < 1e-6
    assert abs((back.roll_deg - roll + 180) % 360 - 180) < 1e-6
    assert abs(back.distance_mm - d) < 1e-6


@given(st.floats(0, 359.9), st.floats(-89, 89), st.floats(-179, 179), st.floats(-0.6, 0.6), st.floats(-0.45, 0.45))
@settings(max_examples=200, deadline=None)
def test_viewing_ray_correction(az, el, roll, rx, ry):
    vp = Viewpoint(az, el, roll, 900.0)
    ray = np.array([rx, ry, 1.0])
    pose = viewpoint_to_pose(vp, ray=ray)
    # The model origin lies on the ray at the given distance ...
    np.testing.assert_allclose(pose.t, 900.0 * ray / np.linalg.norm(ray), atol=1e-8)
    # ... and the camera sees it from the viewpoint's direction, not from a direction tilted by the ray.
    c = pose.camera_center_model
    np.testing.assert_allclose(c / np.linalg.norm(c), vp.direction, atol=1e-9)
    # Undoing the correction recovers the viewpoint; ignoring it does not (for an off-centre ray).
    assert pose.allclose(viewpoint_to_pose(pose_to_viewpoint(pose), ray=pose.t), atol_t_mm=1e-6)
    naive = pose_to_viewpoint(pose, ray_correction=False)
    if np.hypot(rx, ry) > 0.1 and abs(el) < 80:
        assert np.linalg.norm(view_direction(naive.azimuth_deg, naive.elevation_deg) - vp.direction) > 0.05


def test_thesis_grid():
    vs = thesis_viewpoints(700.0)
    assert len(vs) == 181
    assert sorted({v.elevation_deg for v in vs}) == [0, 15, 30, 45, 60, 90]
    assert len({(v.azimuth_deg, v.elevation_deg) for v in vs}) == 181
    assert all(v.distance_mm == 700.0 for v in vs)


@pytest.mark.parametrize("level, full, upper", [(1, 42, 25), (2, 162, 89), (3, 642, 337)])
def test_icosphere_viewpoints(level, full, upper):
    vf = icosphere_viewpoints(level, "full")
    vu = icosphere_viewpoints(level, "upper")
    assert (len(vf), len(vu)) == (full, upper)
    assert all(v.elevation_deg >= -1e-6 for v in vu)
    d = np.array([v.direction for v in vf])
    # Near-uniform: every direction's nearest neighbour is at a similar angle.
    cos = d @ d.T
    np.fill_diagonal(cos, -1)
    nn = np.degrees(np.arccos(cos.max(axis=1)))
    assert nn.max() / nn.min() < 1.35


def test_so3_left_jacobian_and_its_inverse():
    from scipy.optimize import approx_fprime

    from finepose.geometry.pose import rotation_exp, rotation_log, so3_left_jacobian, so3_left_jacobian_inverse

    rng = np.random.default_rng(5)
    for w in [np.zeros(3), 1e-8 * rng.normal(size=3), rng.normal(size=3), (np.pi - 1e-4) * np.array([0.0, 0.6, 0.8])]:
        np.testing.assert_allclose(so3_left_jacobian_inverse(w) @ so3_left_jacobian(w), np.eye(3), atol=1e-6)
    w = 0.7 * rng.normal(size=3)
    # exp(w + d) exp(w)^T = exp(J(w) d): the log of it, differentiated at d = 0.
    num = np.array([approx_fprime(np.zeros(3), lambda d, i=i: rotation_log(rotation_exp(w + d) @ rotation_exp(w).T)[i], 1e-7)
                    for i in range(3)])
    np.testing.assert_allclose(so3_left_jacobian(w), num, atol=1e-5)


def test_turns_about_camera_axes_keep_the_centre():
    from finepose.geometry.pose import rotation_exp, turns_about_camera_axes

    pose = Pose(rotation_exp(np.array([0.3, -0.2, 0.5])), np.array([20.0, -10.0, 800.0]))
    centre = np.array([35.0, 5.0, 790.0])
    axes = ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1])
    assert len(turns_about_camera_axes(pose, 6.0, centre)) == 4
    for turned, axis in zip(turns_about_camera_axes(pose, 6.0, centre, in_plane=True), axes, strict=True):
        dR = turned.R @ pose.R.T
        np.testing.assert_allclose(dR, rotation_exp(np.radians(6.0) * np.array(axis, float)), atol=1e-12)
        # The model point at the centre stays where it was; the default pivot is the model origin.
        p = pose.R.T @ (centre - pose.t)
        np.testing.assert_allclose(turned.R @ p + turned.t, centre, atol=1e-9)
    assert all(np.array_equal(t.t, pose.t) for t in turns_about_camera_axes(pose, 6.0))
