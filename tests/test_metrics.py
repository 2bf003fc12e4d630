import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from finepose.evaluate import (
    add, adds, ar_mspd, ar_mssd, ar_vsd, average_recall, azimuth_elevation_errors_deg, contour_re_rmse, mspd,
    mssd, rotation_error_deg, symmetric_rotation_error_deg, translation_error_mm, viewpoint_mpe, vsd_errors,
)
from finepose.geometry import Pose, Viewpoint, viewpoint_to_pose

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
# Four corners of a 100 x 40 mm rectangle in the model XY plane: symmetric under 180 deg about Z.
RECT = np.array([[-50.0, -20, 0], [50, -20, 0], [50, 20, 0], [-50, 20, 0]])


def test_rotation_and_translation_errors():
    Rz90 = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    assert rotation_error_deg(Rz90, np.eye(3)) == pytest.approx(90.0)
    assert rotation_error_deg(np.eye(3), np.eye(3)) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(np.diag([1.0, -1, -1]), np.eye(3)) == pytest.approx(180.0)
    assert translation_error_mm([1, 2, 3], [4, 6, 3]) == pytest.approx(5.0)
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    syms = np.stack([np.eye(3), flip])
    assert symmetric_rotation_error_deg(flip, np.eye(3), syms) == pytest.approx(0.0, abs=1e-6)
    assert symmetric_rotation_error_deg(Rz90, np.eye(3), syms) == pytest.approx(90.0)


def test_add_adds_mssd_for_a_translation():
    gt = Pose(np.eye(3), [0, 0, 1000.0])
    est = Pose(np.eye(3), [3.0, 4.0, 1000.0])
    assert add(est, gt, RECT) == pytest.approx(5.0)
    assert mssd(est, gt, RECT) == pytest.approx(5.0)
    assert adds(est, gt, RECT) == pytest.approx(5.0)  # corners are far apart: nearest is the same corner
    # Planar points at one depth: every projection moves by fx * dx / z.
    est_x = Pose(np.eye(3), [10.0, 0.0, 1000.0])
    assert mspd(est_x, gt, RECT, K) == pytest.approx(600.0 * 10.0 / 1000.0)


def test_symmetric_flip_scores_as_correct():
    gt = Pose(Rotation.from_euler("x", 30, degrees=True).as_matrix(), [0, 0, 800.0])
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    est = Pose(gt.R @ flip, gt.t)
    syms = (np.stack([np.eye(3), flip]), np.zeros((2, 3)))
    assert add(est, gt, RECT) == pytest.approx(np.mean(np.linalg.norm(2 * RECT, axis=1)))
    assert adds(est, gt, RECT) == pytest.approx(0.0, abs=1e-9)
    assert mssd(est, gt, RECT) == pytest.approx(2 * np.linalg.norm(RECT[0]))
    assert mssd(est, gt, RECT, syms) == pytest.approx(0.0, abs=1e-9)
    assert mspd(est, gt, RECT, K, syms) == pytest.approx(0.0, abs=1e-9)
    assert mspd(est, gt, RECT, K) > 50


def test_eggbox_flip_with_its_bop_symmetry(lmo_models, lmo_dataset):
    egg = lmo_models[10]
    im = next(lmo_dataset.images())
    gt = next(g for g in im.gt if g.obj_id == 10).pose
    S = egg.symmetries_discrete[0]
    est = gt @ Pose(S[:3, :3], S[:3, 3])
    pts = egg.eval_points()
    syms = egg.symmetry_transforms()
    assert mssd(est, gt, pts) > 0.5 * egg.diameter_mm  # wrong without symmetry ...
    assert mssd(est, gt, pts, syms) < 1e-3  # ... exactly right with it
    assert mspd(est, gt, pts, im.camera.K, syms) < 1e-3
    assert ar_mssd(np.array([mssd(est, gt, pts, syms)]), np.array([egg.diameter_mm])) == 1.0


def test_continuous_symmetry(cylinder_model):
    gt = Pose(np.eye(3), [0, 0, 600.0])
    est = Pose(Rotation.from_euler("z", 37, degrees=True).as_matrix(), [0, 0, 600.0])
    pts = cylinder_model.eval_points()
    assert mssd(est, gt, pts) > 15
    # The 0.01 rad sampling leaves at most r * step / 2 of residual.
    assert mssd(est, gt, pts, cylinder_model.symmetry_transforms()) < 30 * 0.01


def test_average_recalls_by_hand():
    assert ar_mspd(np.array([4.0, 12.0, 60.0])) == pytest.approx((10 + 8 + 0) / 30)
    # At 1280 px the thresholds double (10..100): 12 px passes 9 of them, 60 px passes 4.
    assert ar_mspd(np.array([4.0, 12.0, 60.0]), image_width=1280) == pytest.approx((10 + 9 + 4) / 30)
    d = np.array([100.0, 100.0, 200.0, 200.0])
    e = np.array([0.0, 12.0, 55.0, np.inf])  # fractions of diameter: 0, 0.12, 0.275, inf
    assert ar_mssd(e, d) == pytest.approx((10 + 8 + 5 + 0) / 40)
    assert average_recall(np.array([1.0, 3.0]), np.array([2.0, 4.0])) == pytest.approx(0.75)
    assert np.isnan(ar_mspd(np.array([])))


def test_vsd():
    depth = np.zeros((40, 40), np.float32)
    depth[10:30, 10:30] = 500.0
    assert vsd_errors(depth, depth, depth, K, 100.0) == [0.0] * 10
    shifted = np.zeros_like(depth)
    shifted[10:30, 20:40] = 500.0
    e = vsd_errors(shifted, depth, depth, K, 100.0)
    # Half of the union (20x20 + 20x20 - 20x10 overlap = 600) is the overlap of 200: 400/600 wrong.
    assert e[0] == pytest.approx(400 / 600)
    farther = np.where(depth > 0, 530.0, 0).astype(np.float32)
    e2 = vsd_errors(farther, depth, depth, K, 100.0)  # 30 mm off at 100 mm diameter: 0.3 (x ray factor)
    assert e2[0] == 1.0 and e2[-1] == 0.0
    assert ar_vsd(np.array([e2])) == pytest.approx(np.mean(np.array(e2)[:, None] < np.arange(0.05, 0.51, 0.05)))
    assert vsd_errors(np.zeros_like(depth), np.zeros_like(depth), depth, K, 100.0) == [1.0] * 10


def test_thesis_viewpoint_errors():
    a = viewpoint_to_pose(Viewpoint(350.0, 10.0, 0.0, 700.0))
    b = viewpoint_to_pose(Viewpoint(10.0, 20.0, 5.0, 900.0))
    daz, delv = azimuth_elevation_errors_deg(a, b)
    assert daz == pytest.approx(20.0) and delv == pytest.approx(10.0)
    assert viewpoint_mpe(a, a) == pytest.approx(0.0, abs=1e-9)
    opposite = viewpoint_to_pose(Viewpoint(170.0, -10.0, 0.0, 700.0))
    assert viewpoint_mpe(a, opposite) == pytest.approx(2.0)


def test_contour_re_rmse_of_a_grown_square():
    from finepose.render.contour import resample_closed

    sq = np.array([[0.0, 0], [100, 0], [100, 100], [0, 100]])
    (obs,) = resample_closed(sq, 400)
    model = (obs - 50) * 1.1 + 50  # 5 px outside every edge
    re, rmse = contour_re_rmse(model, obs)
    assert 0.05 <= re <= 0.053 and 0.05 <= rmse <= 0.055
    assert contour_re_rmse(obs, obs)[0] < 1e-3
    # Size does not matter: the observed box is normalised to the unit square.
    assert contour_re_rmse(model * 3, obs * 3)[0] == pytest.approx(re, rel=1e-6)


def test_contour_re_rmse_leaves_out_what_faces_occluded_stretches():
    from finepose.render.contour import resample_closed

    sq = np.array([[0.0, 0], [100, 0], [100, 100], [0, 100]])
    (obs,) = resample_closed(sq, 400)
    hidden = obs[:, 1] > 1e-9  # only the top edge is the object's own outline; the rest is an occluder's
    # At the truth the model's points along the hidden stretch are not measured against the top edge.
    assert contour_re_rmse(obs, obs, image_occluded=hidden)[0] < 1e-3
    # The box stays the whole outline's: a top edge 5 px too high is 0.05 of it.
    model = obs.copy()
    model[~hidden, 1] -= 5.0
    assert contour_re_rmse(model, obs, image_occluded=hidden)[0] == pytest.approx(0.05, abs=1e-3)
    # A model point bulging into the background away from the hidden stretch still counts.
    out = np.vstack([obs, [[50.0, -20.0]]])
    assert contour_re_rmse(out, obs, image_occluded=hidden)[0] > contour_re_rmse(obs, obs, image_occluded=hidden)[0]
    assert np.isnan(contour_re_rmse(obs, obs, image_occluded=np.ones(len(obs), bool))[0])
    # An occluder cuts the object in two: the other piece's outline is observed outline too.
    (piece,) = resample_closed(sq + [150.0, 0.0], 800)
    both = np.vstack([obs, piece])
    assert contour_re_rmse(both, obs)[0] > 0.1
    assert contour_re_rmse(both, obs, more_image_points_px=piece)[0] < 1e-3
    assert contour_re_rmse(both, obs, more_image_points_px=piece, more_image_occluded=np.ones(len(piece), bool))[0] < 1e-3


def test_box_iou():
    from finepose.evaluate import box_iou

    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0
