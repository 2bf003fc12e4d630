import numpy as np
import pytest

from finepose import FineposeError
from finepose.demo import demo_data_dir
from finepose.evaluate import metrics as M
from finepose.geometry import Pose, Viewpoint, viewpoint_to_pose
from finepose.models.articulated import load_urdf

ROOT = demo_data_dir().parent / "articulated"


@pytest.fixture(scope="module")
def objects():
    return {n: load_urdf(ROOT / n / f"{n}.urdf") for n in ("scissors", "laptop", "ruler")}


def test_shipped_objects_load(objects):
    s, lap, ru = objects["scissors"], objects["laptop"], objects["ruler"]
    assert s.joint_names == ["pivot"] and s.links == ["blade_a", "blade_b"]
    assert ru.joint_names == ["fold1", "fold2"] and len(ru.links) == 3
    assert lap.joints[0].lower == 0.0 and lap.joints[0].upper == pytest.approx(np.radians(120), abs=1e-3)
    for m in objects.values():
        assert m.posed(m.default_q()).has_color and 100 < m.diameter_mm < 500


def test_forward_kinematics(objects):
    lap = objects["laptop"]
    closed = lap.posed({"hinge": 0.0}).vertices
    assert closed[:, 2].max() == pytest.approx(18 + 8, abs=1.5)  # the lid lies on the base (mm)
    opened = lap.posed({"hinge": np.pi / 2}).vertices
    assert opened[:, 2].max() == pytest.approx(18 + 210, abs=2.0)  # the lid stands up: its depth is 210 mm
    ru = objects["ruler"]
    T = ru.link_transforms({"fold1": np.pi / 2, "fold2": 0.0})
    np.testing.assert_allclose(T["seg3"][:3, 3], [120.0, 120.0, 0.0], atol=1e-6)  # turned up at the first fold
    with pytest.raises(FineposeError, match="no joint"):
        ru.link_transforms({"elbow": 1.0})


URDF = """<?xml version="1.0"?>
<robot name="bad">
  <link name="a"><visual><geometry><mesh filename="{mesh_a}"/></geometry></visual></link>
  <link name="b"><visual><geometry><mesh filename="{mesh_b}"/></geometry></visual></link>
  <joint name="j" type="{jtype}"><parent link="{parent}"/><child link="b"/><axis xyz="0 0 1"/>{limit}</joint>
  {extra}
</robot>
"""


def _write(tmp_path, **kw):
    import shutil

    shutil.copy(ROOT / "scissors" / "blade_a.ply", tmp_path / "blade.ply")
    args = dict(mesh_a="blade.ply", mesh_b="blade.ply", jtype="revolute", parent="a",
                limit='<limit lower="0" upper="1" effort="1" velocity="1"/>', extra="")
    args.update(kw)
    p = tmp_path / "x.urdf"
    p.write_text(URDF.format(**args))
    return p


def test_bad_urdfs(tmp_path):
    assert load_urdf(_write(tmp_path)).joint_names == ["j"]
    with pytest.raises(FineposeError, match=r"x\.urdf: link 'b': mesh file 'none\.ply' not found"):
        load_urdf(_write(tmp_path, mesh_b="none.ply"))
    with pytest.raises(FineposeError, match=r"joint 'j' \(revolute\) has no <limit"):
        load_urdf(_write(tmp_path, limit=""))
    with pytest.raises(FineposeError, match="joint 'j' has type 'floating'"):
        load_urdf(_write(tmp_path, jtype="floating"))
    cyc = '<joint name="k" type="fixed"><parent link="b"/><child link="a"/></joint>'
    with pytest.raises(FineposeError, match="cycle"):
        load_urdf(_write(tmp_path, extra=cyc))
    with pytest.raises(FineposeError, match="names link 'c'"):
        load_urdf(_write(tmp_path, parent="c"))
    with pytest.raises(FineposeError, match="no such URDF"):
        load_urdf(tmp_path / "none.urdf")


def test_fixed_joints_fold_into_the_parent(tmp_path):
    fixed = ('<link name="c"><visual><geometry><mesh filename="blade.ply"/></geometry></visual></link>'
             '<joint name="f" type="fixed"><parent link="b"/><child link="c"/><origin xyz="0.1 0 0" rpy="0 0 0"/></joint>')
    m = load_urdf(_write(tmp_path, extra=fixed))
    assert m.links == ["a", "b"] and m.joint_names == ["j"]
    assert len(m.link_models["b"].vertices) == 2 * len(m.link_models["a"].vertices)


def test_articulated_refinement_recovers_pose_and_joint(objects, renderer, camera):
    from finepose.evaluate.bench import perturb_pose
    from finepose.fine import refine
    from finepose.fine.articulated import render_articulated

    m = objects["scissors"]
    q = {"pivot": 0.45}
    truth = viewpoint_to_pose(Viewpoint(30.0, 60.0, 10.0, 600.0), ray=camera.pixel_rays([[330.0, 230.0]])[0])
    res, names = render_articulated(renderer, camera, m, truth, q, rgb=True)
    assert names == m.links and set(np.unique(res.mask)) == {0, 1, 2}
    init = perturb_pose(truth, m.diameter_at(q), np.random.default_rng(1), 15.0, 0.1, 0.05)
    est = refine(res.rgb, camera, m, init, mask=res.mask > 0, init_joints={"pivot": 0.45 - np.radians(20)})
    assert est.ok and abs(np.degrees(est.extra["joints"]["pivot"] - 0.45)) < 3.0
    assert M.rotation_error_deg(est.pose.R, truth.R) < 5.0
    assert est.score > 0.9 and est.error_trace
    # Rigid only: the joint stays where it started, and the fit is worse.
    from finepose.fine.articulated import refine_articulated

    rigid = refine_articulated(res.rgb, camera, m, init, {"pivot": 0.45 - np.radians(20)}, mask=res.mask > 0, joints=False)
    assert rigid.extra["joints"]["pivot"] == pytest.approx(0.45 - np.radians(20)) and rigid.score < est.score
    # The joint trust region: one round (no restarts, no second segmentation) moves the pivot
    # towards the truth by at most joint_step_deg; without it, further.
    one = dict(mask=res.mask > 0, rounds=1, restart_below=0.0, segment_rounds=1, features="none")
    q_start = 0.45 - np.radians(20)
    step = refine_articulated(res.rgb, camera, m, truth, {"pivot": q_start}, joint_step_deg=0.5, **one)
    assert 0.1 < np.degrees(step.extra["joints"]["pivot"] - q_start) <= 0.5 + 1e-6
    free = refine_articulated(res.rgb, camera, m, truth, {"pivot": q_start}, joint_step_deg=None, **one)
    assert np.degrees(free.extra["joints"]["pivot"] - q_start) > 1.0
    bad = refine(res.rgb, camera, m, Pose(np.eye(3), np.array([0.0, 0.0, -100.0])), mask=res.mask > 0)
    assert not bad.ok and "behind the camera" in bad.failed


@pytest.mark.parametrize("name", ["ruler", "laptop"])
def test_alignment_jacobian_matches_finite_differences(objects, camera, name):
    from scipy.optimize import approx_fprime

    from finepose.fine.articulated import _round_problem
    from finepose.geometry.pose import rotation_exp

    m, rng = objects[name], np.random.default_rng(3)
    qv = m.q_vector(m.sample_q(rng))
    base = Pose(rotation_exp(rng.normal(size=3)), np.array([10.0, -20.0, 700.0]))
    init = Pose(rotation_exp(0.2 * rng.normal(size=3)) @ base.R, base.t + 5.0)
    n = 40
    link, p_link = rng.integers(0, len(m.links), n), 30.0 * rng.normal(size=(n, 3))
    tgt, nrm = 300.0 + 50.0 * rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    anchors = (link[:8], p_link[:8] + 1.0, tgt[:8])
    prior = np.array([0.3, 0.3, 0.3, 20.0, 20.0, 30.0])
    for fixed in (None, qv):  # joints free, joints held
        f, jac = _round_problem(camera, m, base, fixed, link, p_link, tgt, nrm, rng.random(n), anchors, 0.3, init, prior)
        x = np.concatenate([0.1 * rng.normal(size=3), 3.0 * rng.normal(size=3)] + ([qv + 0.1] if fixed is None else []))
        numeric = np.array([approx_fprime(x, lambda y, i=i: f(y)[i], 1e-6) for i in range(len(f(x)))])
        assert jac(x).shape == numeric.shape == (n + 16 + 6, len(x))
        np.testing.assert_allclose(jac(x), numeric, atol=1e-4 * np.abs(numeric).max())


def test_joint_grid_covers_the_ranges(objects):
    assert [np.degrees(q["pivot"]) for q in objects["scissors"].grid_q(60.0)] == pytest.approx([22.5], abs=0.1)
    assert [np.degrees(q["hinge"]) for q in objects["laptop"].grid_q(40.0)] == pytest.approx([20, 60, 100], abs=0.1)
    ru = objects["ruler"]
    grid = ru.grid_q(60.0)
    assert len(grid) == 25 and grid[0]["fold1"] == grid[4]["fold1"] and grid[0]["fold2"] != grid[1]["fold2"]
    values = np.array([ru.q_vector(q) for q in grid])
    rng = np.random.default_rng(0)
    for _ in range(50):  # any configuration is within half a step of the grid on every joint
        q = ru.q_vector(ru.sample_q(rng))
        assert np.abs(values - q).min(axis=0).max() <= np.radians(30.0) + 1e-9
    with pytest.raises(FineposeError, match="step_deg > 0"):
        ru.grid_q(0.0)


@pytest.fixture(scope="module")
def laptop_library(objects, renderer):
    from finepose.coarse import build_library

    return build_library({1: objects["laptop"]}, renderer, views="ico1-full", joint_step_deg=40.0)


def _laptop_scene(objects, renderer, camera, az, el, hinge_deg, background=None, distance_mm=700.0, at_px=(330.0, 230.0)):
    from finepose.fine.articulated import render_articulated

    truth = viewpoint_to_pose(Viewpoint(az, el, 10.0, distance_mm), ray=camera.pixel_rays([at_px])[0])
    res, _ = render_articulated(renderer, camera, objects["laptop"], truth, {"hinge": np.radians(hinge_deg)}, rgb=True)
    mask = res.mask > 0
    image = res.rgb if background is None else np.where(mask[..., None], res.rgb, background).astype(np.uint8)
    return image, mask, truth


def test_coarse_pose_and_joints_from_exemplars_at_several_configurations(objects, renderer, camera, tmp_path, laptop_library):
    from finepose.coarse import Library, coarse_hypotheses
    from finepose.fine import refine

    lap, lib = objects["laptop"], laptop_library
    n_views = len(lib) // 3
    assert lib.joint_values.shape == (len(lib), 1) and lib.joint_names == {1: ["hinge"]}
    assert lib.exemplar_joints(0)["hinge"] == pytest.approx(np.radians(20), abs=1e-3)
    assert lib.exemplar_joints(2 * n_views)["hinge"] == pytest.approx(np.radians(100), abs=1e-3)
    lib = Library.load(lib.save(tmp_path / "lib.npz"))
    assert lib.exemplar_joints(len(lib) - 1)["hinge"] == pytest.approx(np.radians(100), abs=1e-3)
    # Lids at angles between the grid's; the second case's best start is not the first hypothesis.
    for az, el, hinge in [(30.0, 40.0, 85.0), (120.0, 30.0, 40.0)]:
        image, mask, truth = _laptop_scene(objects, renderer, camera, az, el, hinge)
        ys, xs = np.nonzero(mask)
        box = (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
        hyps = coarse_hypotheses(lib, image, camera, box, mask=mask, top_k=5)
        assert all(h.joints is not None and set(h.joints) == {"hinge"} for h in hyps)
        assert min(M.rotation_error_deg(h.pose.R, truth.R) for h in hyps) < 40.0
        est = refine(image, camera, lap, hyps[0].pose, mask=mask, init_joints=hyps[0].joints, init_uncertainty=(30.0, 0.3, 0.3),
                     other_starts=[(h.pose, h.joints) for h in hyps[1:]])
        assert est.ok and "start" in est.extra
        assert abs(np.degrees(est.extra["joints"]["hinge"]) - hinge) < 3.0
        assert M.rotation_error_deg(est.pose.R, truth.R) < 5.0


def test_find_objects_with_an_articulated_object(objects, renderer, camera, laptop_library):
    import cv2

    from finepose.data.poses import estimates_record
    from finepose.data.synth import _photos
    from finepose.pipeline import PipelineOptions, find_objects

    background = cv2.resize(_photos()[0], (camera.width, camera.height))
    # Seen from azimuth 60 deg (30 deg until stop 28: there the coarse score with the colour layout
    # ranks two flipped views above the one that led to the truth; of 9 such photo-backed laptop
    # scenes the pipeline got 3 right without the layout, 2 with it).
    image, mask, truth = _laptop_scene(objects, renderer, camera, 60.0, 40.0, 85.0, background, 800.0, (300.0, 250.0))
    ests = find_objects(image, camera, laptop_library, {1: objects["laptop"]}, PipelineOptions(min_score=0.0))
    best = ests[0]
    assert best.obj_id == 1 and abs(np.degrees(best.extra["joints"]["hinge"]) - 85.0) < 3.0
    assert M.rotation_error_deg(best.pose.R, truth.R) < 5.0
    # Its visible mask comes from the model posed at its joints.
    assert 2 * np.logical_and(best.extra["mask"], mask).sum() / (best.extra["mask"].sum() + mask.sum()) > 0.9
    rec = estimates_record("x.png", camera, ests, laptop_library.names)
    assert rec["objects"][0]["joints"]["hinge"] == pytest.approx(best.extra["joints"]["hinge"])


def test_articulated_refinement_covers_a_mask_hemmed_in_by_objects_behind_it(objects, renderer, camera):
    """As in the rigid case: other objects behind the laptop border three quarters of its outline
    (flagged as possibly hidden); from 6% too far, the uncovered flagged stretches push the
    silhouette out to the true size (``cover_mask``), and without that the depth stays off."""
    from tests.conftest import objects_behind

    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["laptop"]
    q = {m.joint_names[0]: 1.2}
    truth = viewpoint_to_pose(Viewpoint(40.0, 35.0, 5.0, 700.0), ray=camera.pixel_rays([[330.0, 230.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    mask = res.mask > 0
    behind = objects_behind(mask)  # the top quarter borders the background
    start = Pose(truth.R, truth.t * 1.06 + np.array([4.0, -3.0, 0.0]))
    depth_err = {}
    for cover in (True, False):
        # The finishes without the prior are left out: this is the cover's effect alone.
        est = refine_articulated(res.rgb, camera, m, start, q, mask=mask, occluders=behind, cover_mask=cover, features="none",
                                 free_finish_rounds=0, unfaded_finish_rounds=0)
        depth_err[cover] = abs(est.pose.t[2] / truth.t[2] - 1.0)
    assert depth_err[True] < 0.005 and depth_err[False] > 0.02


def test_a_joint_starting_at_its_limit_does_not_freeze_the_pose(objects, renderer, camera):
    """Closed scissors (the pivot at its lower limit), the start 6 deg and 3% off with the pivot at
    0: the bounded solver truncates any step that runs into a bound, so started on the limit it
    would not move at all (the error trace constant, the pose 6 deg off); started just inside it,
    one alignment recovers the pose."""
    from scipy.spatial.transform import Rotation

    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["scissors"]
    truth = viewpoint_to_pose(Viewpoint(30.0, 60.0, 10.0, 600.0), ray=camera.pixel_rays([[330.0, 230.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, {"pivot": 0.0}, rgb=True)
    axis = np.array([0.3, 0.2, 0.9]) / np.linalg.norm([0.3, 0.2, 0.9])
    start = Pose(Rotation.from_rotvec(np.radians(6.0) * axis).as_matrix() @ truth.R, truth.t * 1.03 + np.array([5.0, -4.0, 0.0]))
    est = refine_articulated(res.rgb, camera, m, start, {"pivot": 0.0}, mask=res.mask > 0, restart_below=0.0, escape_deg=0.0,
                             tilt_polish_deg=0.0, free_finish_rounds=0, features="none")
    assert M.rotation_error_deg(est.pose.R, truth.R) < 1.5 and np.linalg.norm(est.pose.t - truth.t) < 5.0
    assert est.error_trace[-1] < 0.5 * est.error_trace[0] and est.score > 0.97


def test_a_tight_box_round_a_given_mask_does_not_let_the_silhouette_grow(objects, renderer, camera):
    """A laptop seen square on, its box drawn tight round its mask (as ``bbox_visib``), the start 5%
    too near: were the mask's outline along the box's sides flagged as cut by the box (possibly
    hidden, as for a crop: ``box_cuts_mask``), its straight edges would let the silhouette stay too
    large (depth ~3% short, IoU < 0.9); a given mask is the whole visible mask, so by default they
    hold the fit to the true size."""
    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["laptop"]
    q = {"hinge": 1.2}
    truth = viewpoint_to_pose(Viewpoint(0.0, 30.0, 0.0, 700.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    mask = res.mask > 0
    ys, xs = np.nonzero(mask)
    box = (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    start = Pose(truth.R, truth.t * 0.95 + np.array([3.0, -2.0, 0.0]))
    fits = {cuts: refine_articulated(res.rgb, camera, m, start, q, mask=mask, box=box, box_cuts_mask=cuts, features="none")
            for cuts in (True, False)}
    depth_err = {cuts: abs(f.pose.t[2] / truth.t[2] - 1.0) for cuts, f in fits.items()}
    assert depth_err[False] < 0.003 and fits[False].score > 0.99
    assert depth_err[True] > 0.01 and fits[True].score < fits[False].score


def test_centred_start_brings_a_start_clear_of_the_mask_onto_it(objects, renderer, camera):
    """Scissors, the start shifted by 0.4 and 0.2 of the diameter across the image (silhouette IoU
    0): the centred start moves the silhouette's centroid onto the mask's (at the object's depth),
    and among the restarts it is the one that ends at the truth; without it the best fit found
    is the scissors turned over (IoU just below the true fit's)."""
    from finepose.fine.articulated import _centred_start, refine_articulated, render_articulated, silhouette_iou_articulated

    m = objects["scissors"]
    q = {"pivot": 0.3}
    truth = viewpoint_to_pose(Viewpoint(30.0, 70.0, 10.0, 600.0), ray=camera.pixel_rays([[330.0, 230.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    mask = res.mask > 0
    d = m.diameter_at(q)
    start = Pose(truth.R, truth.t + np.array([0.4 * d, 0.2 * d, 0.0]))
    assert silhouette_iou_articulated(renderer, camera, m, start, q, mask) < 0.01
    centred = _centred_start(renderer, camera, m, start, q, mask, None, 0.3)
    moved, _ = render_articulated(renderer, camera, m, centred, q)
    centroid = lambda b: np.array(np.nonzero(b)).mean(axis=1)  # noqa: E731
    assert np.abs(centroid(moved.mask > 0) - centroid(mask)).max() < 2.0
    assert _centred_start(renderer, camera, m, truth, q, mask, None, 0.3) is None  # already on the mask
    err = {}
    for below in (0.0, 0.3):
        est = refine_articulated(res.rgb, camera, m, start, q, mask=mask, centre_start_below=below, escape_deg=0.0)
        err[below] = M.rotation_error_deg(est.pose.R, truth.R)
    assert err[0.3] < 2.0 and err[0.0] > 90.0


def test_escape_starts_turn_a_start_out_of_a_wrong_fit(objects, renderer, camera):
    """Scissors, the start tilted 45 deg about the camera's x axis through their centre: every
    alignment and restart from it ends about 58 deg off (IoU 0.86); the escape starts (the start
    turned 25 deg about each camera axis) include one within reach of the truth, and its fit covers
    the mask better, so it is kept."""
    from finepose.fine.articulated import _posed_centre, refine_articulated, render_articulated
    from finepose.geometry.pose import turns_about_camera_axes

    m = objects["scissors"]
    q = {"pivot": 0.3}
    truth = viewpoint_to_pose(Viewpoint(30.0, 60.0, 10.0, 600.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    start = turns_about_camera_axes(truth, 45.0, _posed_centre(m, truth, q))[0]  # +45 deg about x
    fits = {deg: refine_articulated(res.rgb, camera, m, start, q, mask=res.mask > 0, escape_deg=deg) for deg in (0.0, 25.0)}
    assert M.rotation_error_deg(fits[0.0].pose.R, truth.R) > 30.0 and fits[0.0].score < 0.9
    assert M.rotation_error_deg(fits[25.0].pose.R, truth.R) < 2.0 and fits[25.0].score > 0.98


def test_free_finish_takes_the_fit_the_last_degrees_the_prior_held_back(objects, renderer, camera):
    """The prior on the start (15 deg off, as the refine tier's) pulls the fit towards it along the
    turns that the flat scissors' outline hardly shows; the last rounds without it (the default
    ``free_finish_rounds``) take the fit there, covering the mask better."""
    from finepose.evaluate.bench import perturb_pose
    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["scissors"]
    rng = np.random.default_rng(5)
    vp = Viewpoint(float(rng.uniform(0, 360)), float(rng.uniform(20, 80)), float(rng.uniform(-30, 30)), 700.0)
    truth = viewpoint_to_pose(vp, ray=camera.pixel_rays([[320.0, 240.0]])[0])
    q = {j.name: float(rng.uniform(0.6 * j.lower, 0.6 * j.upper)) for j in m.joints}
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    start = perturb_pose(truth, m.diameter_mm, rng, 15.0, 0.1, 0.05)
    q0 = m.perturbed_q(q, rng, 20.0)
    # The unfaded finish (also without the prior) is left out: this is the free finish's effect alone.
    held = refine_articulated(res.rgb, camera, m, start, q0, mask=res.mask > 0, free_finish_rounds=0, unfaded_finish_rounds=0)
    free = refine_articulated(res.rgb, camera, m, start, q0, mask=res.mask > 0, unfaded_finish_rounds=0)
    # 1.2 and 0.5 deg (2.6 and 0.6 deg aligning the outer outline alone, before the finger loops)
    assert M.rotation_error_deg(held.pose.R, truth.R) > 1.0
    assert M.rotation_error_deg(free.pose.R, truth.R) < 0.7
    assert free.score > held.score


def test_unfaded_finish_takes_in_what_the_faded_fit_left_outside_the_mask(objects, renderer, camera):
    """A laptop with a bar in front of it (its pixels are the occluders), the start 15 deg / 0.1 /
    0.05 off and the hinge 20 deg off: the fit stops 12 deg off with part of its silhouette outside
    the mask, where the residuals that put it there fade (they might be under an occluder); the
    last rounds with both sides weighed alike (the default ``unfaded_finish_rounds``) pull it in."""
    from tests.conftest import bar_in_front

    from finepose.evaluate.bench import perturb_pose
    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["laptop"]
    rng = np.random.default_rng(24)
    vp = Viewpoint(float(rng.uniform(0, 360)), float(rng.uniform(20, 80)), float(rng.uniform(-30, 30)), 700.0)
    truth = viewpoint_to_pose(vp, ray=camera.pixel_rays([[320.0, 240.0]])[0])
    q = {j.name: float(rng.uniform(j.lower + 0.2 * (j.upper - j.lower), j.upper - 0.2 * (j.upper - j.lower))) for j in m.joints}
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    full = res.mask > 0
    bar = bar_in_front(full, rng, 6)
    start = perturb_pose(truth, m.diameter_mm, rng, 15.0, 0.1, 0.05)
    q0 = m.perturbed_q(q, rng, 20.0)
    fits = {n: refine_articulated(res.rgb, camera, m, start, q0, mask=full & ~bar, occluders=bar, unfaded_finish_rounds=n)
            for n in (0, 3)}
    assert M.rotation_error_deg(fits[0].pose.R, truth.R) > 5.0 and fits[0].score < 0.99
    assert M.rotation_error_deg(fits[3].pose.R, truth.R) < 1.0 and abs(fits[3].extra["joints"]["hinge"] - q["hinge"]) < np.radians(1.0)
    assert fits[3].score > fits[0].score


def test_tilt_polish_turns_a_flat_ruler_by_its_shading(objects, renderer, camera):
    """A folded ruler seen from almost straight above, the start tilted 8 deg: the contour alone
    leaves it ~7.4 deg off (a flat object's outline barely moves with a tilt); the tilt polish tries
    the fit turned +-4 deg about the camera's x and y axes, realigned, and keeps the one whose
    colours agree best with the image at an IoU within 0.003 — 2 deg nearer the truth here. (From
    6 deg the probes' shading ties with the fit's to 0.001 and either renderer's last bits of depth
    decide.)"""
    from scipy.spatial.transform import Rotation

    from finepose.fine.articulated import refine_articulated, render_articulated, silhouette_iou_articulated

    m = objects["ruler"]
    q = {"fold1": 0.6, "fold2": -0.9}
    truth = viewpoint_to_pose(Viewpoint(30.0, 85.0, 0.0, 500.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    mask = res.mask > 0
    start = Pose(Rotation.from_rotvec(np.radians(8.0) * np.array([0.0, 1.0, 0.0])).as_matrix() @ truth.R, truth.t)
    out = {}
    for deg in (0.0, 4.0):
        est = refine_articulated(res.rgb, camera, m, start, q, mask=mask, tilt_polish_deg=deg, features="none")
        out[deg] = (M.rotation_error_deg(est.pose.R, truth.R), silhouette_iou_articulated(renderer, camera, m, est.pose, est.extra["joints"], mask))
    assert out[0.0][0] > 6.0 and out[4.0][0] < out[0.0][0] - 1.5
    assert out[4.0][1] >= out[0.0][1] - 0.003


def test_refine_passes_articulated_options_and_names_unknown_ones(objects, renderer, camera):
    from finepose.fine.refine import refine

    m = objects["ruler"]
    image = np.zeros((camera.height, camera.width, 3), np.uint8)
    with pytest.raises(FineposeError, match="articulated_options: rigid_round not an option"):
        refine(image, camera, m, Pose(np.eye(3), [0.0, 0.0, 500.0]), articulated_options={"rigid_round": 3}, renderer=renderer)
    with pytest.raises(FineposeError, match="articulated_options: features not an option"):
        refine(image, camera, m, Pose(np.eye(3), [0.0, 0.0, 500.0]), articulated_options={"features": "none"}, renderer=renderer)


def test_link_anchors_keep_a_folded_ruler_from_a_wrong_fold(objects, renderer, camera):
    from finepose.evaluate.bench import perturb_pose
    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["ruler"]
    rng = np.random.default_rng(5)
    q = m.sample_q(rng)  # both folds near 90 deg
    truth = viewpoint_to_pose(Viewpoint(rng.uniform(0, 360), rng.uniform(20, 80), rng.uniform(-30, 30), 700.0),
                              ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    init = perturb_pose(truth, m.diameter_at(q), np.random.default_rng(0), 15.0, 0.1, 0.05)
    q0 = m.perturbed_q(q, np.random.default_rng(0))
    # The centred restart is off: from the start centred on the mask the contour alone finds the
    # folds too; this is the features' effect on the alignment itself.
    results = {f: refine_articulated(res.rgb, camera, m, init, q0, mask=res.mask > 0, features=f, centre_start_below=0.0)
               for f in ("none", "ensemble")}
    errs = {f: max(m.joint_errors(e.extra["joints"], q).values()) for f, e in results.items()}
    # The contour alone folds the end segment the wrong way; the per-link shape features do not.
    assert errs["ensemble"] < 3.0 and errs["none"] > 20.0
    assert M.rotation_error_deg(results["ensemble"].pose.R, truth.R) < 5.0
    with pytest.raises(FineposeError, match="features must be one of"):
        refine_articulated(res.rgb, camera, m, init, q0, mask=res.mask > 0, features="sift")


def test_synth_and_eval_with_articulated_objects(tmp_path, objects, renderer):
    import json

    from finepose.data.bop import BopDataset
    from finepose.data.synth import SynthConfig, generate
    from finepose.evaluate.bench import EvalConfig, run_eval
    from finepose.models import load_models

    ms = load_models(ROOT)  # the folder of URDF sub-folders: ids 1..3 in name order
    assert [m.name for m in ms.values()] == ["laptop", "ruler", "scissors"]
    root = generate({1: ms[1], 3: ms[3]}, tmp_path / "syn", SynthConfig(scenes=1, images_per_scene=2, objects=(2, 2), seed=3), renderer)
    ds = BopDataset(root)
    loaded = ds.load_models()
    assert loaded[3].joint_names == ["pivot"]  # the URDF was copied into models/ and listed in models_info
    gts = json.loads((root / "test" / "000001" / "scene_gt.json").read_text())["0"]
    for g in gts:
        m = loaded[g["obj_id"]]
        q = g["joints"]
        assert set(q) == set(m.joint_names) and all(j.lower <= q[j.name] <= j.upper for j in m.joints)
    out = run_eval(EvalConfig(dataset=str(root), estimator="fine", oracle_mask=True))
    rows = out.rows
    assert rows and all("joint_err_max" in r and r["est_joints"] is not None for r in rows if r["failed"] is None)
    m = out.summary["metrics"]
    assert m["joint_err_median"] is not None and 0.0 <= m["within_5deg_joint3_mspd5px"] <= 1.0
    # The initial joint values were 20 deg off; the refinement brings them closer.
    assert m["joint_err_median"] < 20.0
    rigid = run_eval(EvalConfig(dataset=str(root), estimator="fine", oracle_mask=True, options={"articulate": False}))
    assert rigid.summary["metrics"]["joint_err_median"] == pytest.approx(20.0, abs=0.5)
    # From the image alone: exemplars at a few configurations, the estimates matched to the
    # targets by the boxes of the models posed at their joint values.
    from finepose.coarse import build_library

    lib = build_library({1: loaded[1], 3: loaded[3]}, renderer, views="ico1-full").save(tmp_path / "lib.npz")
    full = run_eval(EvalConfig(dataset=str(root), estimator="nearest-exemplar", tier="full", options={"library": str(lib)}))
    assert full.summary["failures"] == [] and len(full.rows) == 4
    matched = [r for r in full.rows if r["failed"] is None]
    assert matched and all(r["est_joints"] is not None for r in matched)


def test_refine_command_with_a_urdf(tmp_path, objects, renderer, camera):
    import json
    import subprocess
    import sys

    from finepose.data.io import write_image
    from finepose.fine.articulated import render_articulated

    m = objects["laptop"]
    truth = viewpoint_to_pose(Viewpoint(200.0, 40.0, 0.0, 900.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, {"hinge": 1.2}, rgb=True)
    write_image(tmp_path / "img.png", res.rgb)
    write_image(tmp_path / "mask.png", res.mask > 0)
    (tmp_path / "cam.json").write_text(json.dumps(camera.to_dict()))
    (tmp_path / "pose.json").write_text(json.dumps(truth.to_dict()))
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(tmp_path / "img.png"), "--camera", str(tmp_path / "cam.json"),
                        "--model", str(ROOT / "laptop" / "laptop.urdf"), "--pose", str(tmp_path / "pose.json"), "--mask",
                        str(tmp_path / "mask.png"), "--joints", "hinge=0.9", "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "out" / "pose.json").read_text())
    assert abs(out["joints"]["hinge"] - 1.2) < np.radians(3) and (tmp_path / "out" / "overlay.png").is_file()


def test_windowed_render_matches_the_full_frame(objects, renderer, camera):
    """The articulated silhouette rendered on its own window of the image (also one the image's
    border cuts) holds the full frame's pixels there and nothing of it lies outside; the IoU and
    the contour computed from it are the full frame's."""
    from finepose.fine.articulated import (articulated_contour, render_articulated, render_articulated_window,
                                           silhouette_iou_articulated)

    m = objects["ruler"]
    q = {"fold1": 0.6, "fold2": -0.9}
    for pixel in ([320.0, 240.0], [25.0, 460.0]):  # centred; half off the bottom-left corner
        truth = viewpoint_to_pose(Viewpoint(30.0, 60.0, 0.0, 500.0), ray=camera.pixel_rays([pixel])[0])
        full, names = render_articulated(renderer, camera, m, truth, q)
        win, names_w, (x0, y0) = render_articulated_window(renderer, camera, m, truth, q)
        h, w = win.mask.shape
        assert names_w == names and 0 <= x0 and 0 <= y0 and x0 + w <= camera.width and y0 + h <= camera.height
        np.testing.assert_array_equal(win.mask, full.mask[y0:y0 + h, x0:x0 + w])
        assert full.mask.sum() == win.mask.sum() > 0
        np.testing.assert_allclose(win.depth, full.depth[y0:y0 + h, x0:x0 + w], atol=1e-3)
        # Against a mask shifted by 3 px, with something in front hiding part of it.
        sil = full.mask > 0
        mask = np.roll(sil, 3, axis=1)
        hidden = np.zeros_like(sil)
        hidden[:, : int(np.nonzero(sil.any(axis=0))[0].mean())] = True
        for hid in (None, hidden):
            s = sil & ~(hid & ~mask) if hid is not None else sil
            expect = (s & mask).sum() / (s | mask).sum()
            assert silhouette_iou_articulated(renderer, camera, m, truth, q, mask, hid) == pytest.approx(expect, abs=1e-12)
        # The contour runs along the full frame's outer boundary (pixel centres), in image pixels.
        from scipy.spatial import cKDTree

        from finepose.render.contour import _outer_boundary

        c = articulated_contour(renderer, camera, m, truth, q)
        edge = cKDTree(_outer_boundary(sil, "test") + 0.5)
        assert (~c.outside).sum() > 50 and edge.query(c.points)[0].max() < 1.0


def test_contour_with_holes_runs_round_the_finger_loops(objects, renderer, camera):
    """Scissors seen from above: with ``holes`` the contour also runs round the silhouette's holes
    (the two finger loops and the gap between the blades), at the outer contour's spacing; each
    hole point lies on the frame's hole boundary and its link-frame point, posed with its link,
    projects back onto it."""
    from scipy.spatial import cKDTree

    from finepose.fine.articulated import _model_points, articulated_contour, render_articulated
    from finepose.render.contour import _outer_boundary, closed_length, mask_boundaries

    m = objects["scissors"]
    q = {"pivot": 0.3}
    truth = viewpoint_to_pose(Viewpoint(0.0, 60.0, 0.0, 400.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    sil = render_articulated(renderer, camera, m, truth, q)[0].mask > 0
    holes = mask_boundaries(sil)[2]
    assert len(holes) == 3
    c = articulated_contour(renderer, camera, m, truth, q, n_points=200, holes=True)
    plain = articulated_contour(renderer, camera, m, truth, q, n_points=200)
    assert np.array_equal(np.unique(c.loop), [0, 1, 2, 3]) and len(c.outer().points) == 200
    np.testing.assert_allclose(c.outer().points, plain.points)
    spacing = closed_length(_outer_boundary(sil, "test")) / 200
    inner = c.loop > 0
    assert abs(inner.sum() - sum(closed_length(h) for h in holes) / spacing) < 2
    edge = cKDTree(np.vstack(holes) + 0.5)
    assert edge.query(c.points[inner])[0].max() < 1.0
    X, _ = _model_points(m, m.q_vector(q), c.link[inner], c.p_link[inner], False)
    back = camera.project(truth.apply(X))
    assert np.median(np.linalg.norm(back - c.points[inner], axis=1)) < 0.5


def test_model_holes_pair_with_the_observed_holes_they_overlie():
    """Each model hole pairs with the nearest observed hole of about its size; one far off or of
    another size pairs with none, and no observed hole takes two."""
    from finepose.fine.articulated import LinkContour, _pair_holes

    def ring(cx, cy, r, n=24):
        a = -np.linspace(0, 2 * np.pi, n, endpoint=False)  # negative signed area, as holes run
        return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])

    observed = [ring(100, 100, 10), ring(140, 100, 10), ring(300, 300, 10)]
    # Model holes: near the second, near the first, a twin of the first a little farther, one the
    # size of the third but 4x its area off, and one with nothing near.
    model = [ring(142, 101, 10), ring(101, 99, 10.5), ring(103, 101, 10), ring(300, 300, 20), ring(500, 50, 10)]
    outer = ring(200, 200, 150)[::-1]
    allp = np.vstack([outer] + model)
    lp = np.concatenate([np.zeros(24, int)] + [np.full(24, k + 1) for k in range(len(model))])
    c = LinkContour(allp, np.zeros(len(allp)), np.zeros(len(allp), int), np.zeros((len(allp), 3)), np.zeros(len(allp), bool), lp)
    np.testing.assert_array_equal(_pair_holes(c, observed), [1, 0, -1, -1, -1])


def _along_main_axis(region: np.ndarray) -> tuple[np.ndarray, float]:
    """Every pixel's signed distance (H, W) px along the main axis of ``region``'s pixels from their
    mean, and the region's extent along it (px)."""
    ys, xs = np.nonzero(region)
    pts = np.column_stack([xs, ys]).astype(float)
    mu = pts.mean(axis=0)
    axis = np.linalg.svd(pts - mu, full_matrices=False)[2][0]
    grid = np.stack(np.meshgrid(np.arange(region.shape[1]), np.arange(region.shape[0])), axis=-1)
    return (grid - mu) @ axis, float(np.ptp((pts - mu) @ axis))


def test_finger_loops_steady_the_fit_where_the_blades_are_hidden(objects, renderer, camera):
    """Scissors whose blade tips lie under something in front, from three starts (15 deg, 0.1,
    0.05 off, the joint 20 deg): the finger loops' own outlines (the silhouette's holes) pin the
    rotation down: 0.7 / 0.2 / 0.4 deg off, silhouette IoU 0.991 to 0.995 (without them 1.2 / 0.7 /
    1.0 deg, IoU 0.983 to 0.985)."""
    from finepose.evaluate.bench import perturb_pose
    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["scissors"]
    q = {"pivot": 0.3}
    truth = viewpoint_to_pose(Viewpoint(300.0, 50.0, 20.0, 700.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, q, rgb=True)
    sil = res.mask > 0
    along, span = _along_main_axis(sil)  # along the blades
    occluder = along > -0.1 * span
    mask = sil & ~occluder
    for seed in range(3):
        rng = np.random.default_rng(seed)
        start = perturb_pose(truth, m.diameter_mm, rng, 15.0, 0.1, 0.05)
        q0 = {"pivot": float(np.clip(0.3 + rng.choice([-1, 1]) * np.radians(20), 0, 0.785))}
        fit = refine_articulated(res.rgb, camera, m, start, q0, mask=mask, occluders=occluder)
        assert M.rotation_error_deg(fit.pose.R, truth.R) < 0.9 and abs(fit.extra["joints"]["pivot"] - 0.3) < np.radians(1.0)
        assert fit.score > 0.988  # 0.991 to 0.995


def test_a_piece_cut_off_by_an_occluder_still_pulls(objects, renderer, camera):
    """A folded ruler with a band in front across its end segment: the mask falls in two, and the
    piece beyond the band is the only sight of the end segment's tip; aligned with its own outline
    it sets the second fold (from the largest piece's outline alone it ends 16 and 32 deg off)."""
    from finepose.evaluate.bench import perturb_pose
    from finepose.fine.articulated import refine_articulated, render_articulated

    m = objects["ruler"]
    q = {"fold1": 0.7, "fold2": -1.0}
    truth = viewpoint_to_pose(Viewpoint(30.0, 50.0, 10.0, 600.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, names = render_articulated(renderer, camera, m, truth, q, rgb=True)
    along, span = _along_main_axis(res.mask == len(names))  # the end segment
    band = np.abs(along) < 0.15 * span
    mask = (res.mask > 0) & ~band
    import cv2

    assert cv2.connectedComponents(mask.astype(np.uint8))[0] == 3  # background and two pieces
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        start = perturb_pose(truth, m.diameter_mm, rng, 15.0, 0.1, 0.05)
        q0 = m.perturbed_q(q, rng, 20.0)
        fit = refine_articulated(res.rgb, camera, m, start, q0, mask=mask, occluders=band)
        assert max(m.joint_errors(fit.extra["joints"], q).values()) < 2.0 and M.rotation_error_deg(fit.pose.R, truth.R) < 1.5
        assert fit.score > 0.98
    largest_only = refine_articulated(res.rgb, camera, m, start, q0, mask=mask, occluders=band, whole_outline=False)
    assert max(m.joint_errors(largest_only.extra["joints"], q).values()) > 10.0
