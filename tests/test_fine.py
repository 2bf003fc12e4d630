"""Fine alignment on small rendered cases with known truth."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from finepose.evaluate import metrics as M
from finepose.fine import (
    ImageEvidence, bhog_matches, chamfer_matches, ensemble_matches, gather_evidence, lm_icp, prosac_inliers,
    refine, segment_object, shape_context_matches,
)
from finepose.fine.features import Matches, procrustes_normalise
from finepose.geometry import Pose, Viewpoint, viewpoint_to_pose
from finepose.render import model_contour


def _truth(camera, vp=Viewpoint(40, 25, 10, 650)):
    return viewpoint_to_pose(vp, ray=camera.pixel_rays([[300.0, 250.0]])[0])


def _turned(pose, deg, axis=(0.3, 1.0, 0.2), shift=(6.0, -4.0, 20.0)):
    a = np.asarray(axis, float)
    dR = Rotation.from_rotvec(np.radians(deg) * a / np.linalg.norm(a)).as_matrix()
    return Pose(dR @ pose.R, pose.t + np.asarray(shift))


def _mask(renderer, camera, model, pose):
    return renderer.render_mask(camera, model, pose)


def _duck_behind_a_blue_bar(renderer, camera, lmo_models):
    """The duck behind a blue bar 20 px wide that runs on above and below it, on a grey
    background: (duck, its eval points, truth, image, the duck's visible mask, the bar, a start)."""
    duck = lmo_models[9]
    truth, res, bar, start = _behind_a_bar(renderer, camera, duck, 1, 10)
    full = res.mask > 0
    image = np.where(full[..., None], res.rgb, np.uint8(150))
    image[bar] = (40, 90, 200)
    return duck, duck.eval_points(), truth, image, full & ~bar, bar, start


def _behind_a_bar(renderer, camera, model, seed: int, half_width_px: int):
    """A random view of ``model`` 600 mm away in the image centre, its colour render, a vertical
    bar in front of it (conftest's ``bar_in_front``) and a start 15 deg / 0.1 / 0.05 off, all
    drawn from ``seed``: (truth, render, bar, start)."""
    from tests.conftest import bar_in_front

    from finepose.evaluate.bench import perturb_pose

    rng = np.random.default_rng(seed)
    vp = Viewpoint(float(rng.uniform(0, 360)), float(rng.uniform(-30, 80)), float(rng.uniform(-30, 30)), 600.0)
    truth = viewpoint_to_pose(vp, ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res = renderer.render(camera, [(model, truth)], rgb=True)
    bar = bar_in_front(res.mask > 0, rng, half_width_px)
    return truth, res, bar, perturb_pose(truth, model.diameter_mm, rng, 15.0, 0.1, 0.05)


def test_procrustes_normalise():
    pts = np.random.default_rng(0).normal(size=(50, 2)) * 7 + [100, 40]
    n, c, s = procrustes_normalise(pts)
    np.testing.assert_allclose(n.mean(axis=0), 0, atol=1e-12)
    assert np.sqrt(np.mean(np.sum(n**2, axis=1))) == pytest.approx(1.0)
    np.testing.assert_allclose(n * s + c, pts)


def test_chi2_cost():
    from finepose.fine.features import chi2_cost

    rng = np.random.default_rng(0)
    A = rng.dirichlet(np.ones(12), 5)
    B = np.vstack([A[2], np.eye(12)[:3], np.zeros(12)])
    C = chi2_cost(A, B)
    assert C.shape == (5, 5)
    np.testing.assert_allclose(C[2, 0], 0.0, atol=1e-12)  # a histogram against itself
    # Against another histogram, 0.5 * sum (a - b)^2 / (a + b) over the bins where either is
    # non-zero, by the definition; against an empty one, half the mass.
    want = 0.5 * np.sum((A[:, None] - B[None, :4]) ** 2 / (A[:, None] + B[None, :4]), axis=2)
    np.testing.assert_allclose(C[:, :4], want, rtol=1e-12)
    np.testing.assert_allclose(C[:, 4], 0.5, rtol=1e-12)
    np.testing.assert_allclose(chi2_cost(np.eye(3)[:1], np.eye(3)[1:]), 1.0)  # disjoint: 1


@pytest.mark.parametrize("source", ["shape-context", "bhog", "chamfer"])
def test_each_source_matches_a_contour_to_itself_moved(renderer, camera, lmo_models, source):
    """The same contour, shifted, scaled and re-sampled from another start: matches land on the
    corresponding point (index offset known)."""
    model = lmo_models[6]
    pose = _truth(camera)
    c = model_contour(renderer, camera, model, pose, 100)
    shift = 17
    img = np.roll(c.points, -shift, axis=0) * 1.3 + [40.0, -25.0]
    ang = np.roll(c.tangents, -shift)
    ok = np.ones(100, bool)
    if source == "shape-context":
        m = shape_context_matches(c.points, c.tangents, img, ang, ok, ok)
    elif source == "bhog":
        m = bhog_matches(c.points, img, ok, ok)
    else:
        m = chamfer_matches(c.points, c.tangents, img, ang, ok, ok)
    expected = (m.model_idx - shift) % 100
    err = np.minimum(np.abs(m.image_idx - expected), 100 - np.abs(m.image_idx - expected))
    assert len(m) >= 60
    assert np.mean(err <= 2) >= 0.8, source
    assert np.all((m.quality > 0) & (m.quality <= 1))


@pytest.mark.parametrize("local_optimization", [True, False])
def test_prosac_drops_outliers(renderer, camera, lmo_models, local_optimization):
    model = lmo_models[1]
    pose = _truth(camera)
    c = model_contour(renderer, camera, model, pose, 120)
    rng = np.random.default_rng(1)
    img = camera.project(pose.apply(c.points_3d))
    bad = rng.choice(120, 30, replace=False)
    img[bad] += rng.uniform(20, 60, (30, 2)) * rng.choice([-1, 1], (30, 2))
    q = np.where(np.isin(np.arange(120), bad), 0.2, 0.9)
    m = Matches(np.arange(120), np.arange(120), q)
    kept = prosac_inliers(m, c.points_3d, img, camera, _turned(pose, 5), local_optimization=local_optimization)
    assert len(set(kept.model_idx) & set(bad)) <= 2
    assert len(kept) >= 70


def test_ensemble_keeps_agreeing_matches():
    rng = np.random.default_rng(0)
    img = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 80, endpoint=False)), np.sin(np.linspace(0, 2 * np.pi, 80, endpoint=False))]) * 50
    proj = img + rng.normal(0, 0.5, img.shape)
    good = Matches(np.arange(80), np.arange(80), np.full(80, 0.9))
    noisy = Matches(np.arange(80), (np.arange(80) + rng.integers(30, 50, 80)) % 80, np.full(80, 0.9))
    out = ensemble_matches({"a": good, "b": good, "c": noisy}, img, proj)
    assert len(out) >= 70
    assert np.all(out.image_idx == out.model_idx)


@pytest.mark.parametrize("obj_id", [1, 6, 12])
def test_lm_icp_recovers_a_turned_pose(renderer, camera, lmo_models, obj_id):
    model = lmo_models[obj_id]
    truth = _truth(camera)
    start = _turned(truth, 8.0)
    ev = gather_evidence(_mask(renderer, camera, model, truth), None, 120)
    fit = lm_icp(renderer, camera, model, start, ImageEvidence.from_contour(ev.dense))
    pts = model.eval_points()
    assert M.rotation_error_deg(fit.pose.R, truth.R) < 2.0
    assert M.mspd(fit.pose, truth, pts, camera.K) < 2.0
    assert M.mspd(fit.pose, truth, pts, camera.K) < 0.25 * M.mspd(start, truth, pts, camera.K)
    assert fit.error_trace[-1] < fit.error_trace[0]
    assert len(fit.error_trace) == fit.iterations or fit.iterations >= len(fit.error_trace)


@pytest.mark.parametrize("features", ["none", "ensemble"])
def test_refine_with_mask(renderer, camera, lmo_models, features):
    model = lmo_models[9]
    truth = _truth(camera, Viewpoint(120, 30, -15, 700))
    image = renderer.render(camera, [(model, truth)], rgb=True).rgb
    est = refine(image, camera, model, _turned(truth, 10.0), mask=_mask(renderer, camera, model, truth), features=features)
    assert est.ok and est.score > 0.95
    assert M.rotation_error_deg(est.pose.R, truth.R) < 3.0
    assert M.adds(est.pose, truth, model.eval_points()) < 0.05 * model.diameter_mm
    assert est.re < 0.02 and est.iterations > 0 and est.error_trace and est.time_s > 0


@pytest.mark.parametrize("method", ["crf", "grabcut"])
def test_refine_segments_without_a_mask(renderer, camera, lmo_models, method):
    """A coloured model on a textured background, segmented from the silhouette at a pose 8 deg
    and ~20 mm off: the mask follows the object, not the seed."""
    model = lmo_models[5]
    truth = _truth(camera, Viewpoint(200, 20, 5, 800))
    rng = np.random.default_rng(0)
    import cv2

    bg = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640, 3)).astype(np.float32), (0, 0), 6).astype(np.uint8)
    res = renderer.render(camera, [(model, truth)], rgb=True)
    image = np.where((res.mask > 0)[..., None], res.rgb, bg)
    start = _turned(truth, 8.0)
    seg = segment_object(image, camera, model, start, renderer, method=method)
    true_mask = res.mask > 0

    def iou(a):
        return np.logical_and(a, true_mask).sum() / np.logical_or(a, true_mask).sum()

    assert iou(seg) > 0.85
    assert iou(seg) > iou(_mask(renderer, camera, model, start)) + 0.1
    ys, xs = np.nonzero(true_mask)
    box = (xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min())
    est = refine(image, camera, model, start, box=box, features="none", segment_method=method)
    assert est.ok and M.rotation_error_deg(est.pose.R, truth.R) < 4.0
    from finepose import FineposeError

    with pytest.raises(FineposeError, match="segment"):
        segment_object(image, camera, model, start, renderer, method="watershed")


def test_refine_flags_bad_input(renderer, camera, lmo_models):
    model = lmo_models[1]
    truth = _truth(camera)
    image = np.zeros((480, 640, 3), np.uint8)
    empty = np.zeros((480, 640), bool)
    e = refine(image, camera, model, truth, mask=empty)
    assert not e.ok and "too small" in e.failed
    e = refine(image, camera, model, Pose(truth.R, [0, 0, -300.0]))
    assert not e.ok and "behind the camera" in e.failed
    e = refine(image, camera, model, truth, box=(700, 10, 20, 20))
    assert not e.ok and "outside" in e.failed
    far = Pose(truth.R, [5000.0, 0, 600.0])
    e = refine(image, camera, model, far)
    assert not e.ok and e.failed
    from finepose import FineposeError

    with pytest.raises(FineposeError, match="features"):
        refine(image, camera, model, truth, features="sift")
    with pytest.raises(FineposeError, match="segment_method"):
        refine(image, camera, model, truth, segment_method="watershed")
    with pytest.raises(FineposeError, match="does not match"):
        refine(np.zeros((10, 10, 3), np.uint8), camera, model, truth)


def test_refine_command(tmp_path, lmo_root, lmo_dataset):
    im = lmo_dataset.image(2, 3)
    g = im.gt[1]
    from finepose.evaluate.bench import perturb_pose

    init = perturb_pose(g.pose, 201.4, np.random.default_rng(0), 8, 0.05, 0.02)
    (tmp_path / "init.json").write_text(json.dumps(init.to_dict()))
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(im.rgb_path()), "--camera", str(lmo_root / "camera.json"),
                        "--model", str(lmo_root / "models" / "obj_000005.ply"), "--pose", str(tmp_path / "init.json"),
                        "--box", ",".join(map(str, g.bbox_visib)), "--features", "none", "--out", str(tmp_path / "out")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "out" / "pose.json").read_text())
    est = Pose(out["R"], out["t"])
    assert M.rotation_error_deg(est.R, g.pose.R) < M.rotation_error_deg(init.R, g.pose.R)
    assert (tmp_path / "out" / "overlay.png").is_file()
    bad = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(im.rgb_path()), "--camera", str(lmo_root / "camera.json"),
                          "--model", str(lmo_root / "models" / "obj_000005.ply"), "--pose", str(tmp_path / "init.json"),
                          "--box", "1,2,3", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "--box" in bad.stderr and not (tmp_path / "bad").exists()
    bad = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(im.rgb_path()), "--camera", str(lmo_root / "camera.json"),
                          "--model", str(lmo_root / "models" / "obj_000005.ply"), "--pose", str(tmp_path / "init.json"),
                          "--segmentation", "watershed", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "--segmentation" in bad.stderr and not (tmp_path / "bad").exists()
    bad = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(im.rgb_path()), "--camera", str(lmo_root / "camera.json"),
                          "--model", str(lmo_root / "models" / "obj_000005.ply"), "--pose", str(tmp_path / "init.json"),
                          "--occluders", str(tmp_path / "none.png"), "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "none.png" in bad.stderr and not (tmp_path / "bad").exists()


def test_refine_command_reports_the_junction_check(tmp_path, renderer, camera, lmo_models, lmo_root):
    """`finepose refine --mask`: the duck behind a bar nobody segmented (as in
    test_refine_finds_an_occluder_nobody_segmented_by_its_junctions) — pose.json says the check
    ran and kept its second run, and the pose is the truth's; `--no-junction-check` leaves it out
    and the cut misleads the fit."""
    from finepose.data.io import write_image, write_json

    duck, pts, truth, image, visible, _, start = _duck_behind_a_blue_bar(renderer, camera, lmo_models)
    write_image(tmp_path / "image.png", image)
    write_image(tmp_path / "mask.png", (visible * 255).astype(np.uint8))
    write_json(tmp_path / "camera.json", camera.to_dict())
    (tmp_path / "init.json").write_text(json.dumps(start.to_dict()))
    outs = {}
    for name, flag in (("checked", []), ("unchecked", ["--no-junction-check"])):
        r = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(tmp_path / "image.png"), "--camera", str(tmp_path / "camera.json"),
                            "--model", str(lmo_root / "models" / "obj_000009.ply"), "--pose", str(tmp_path / "init.json"),
                            "--mask", str(tmp_path / "mask.png"), "--out", str(tmp_path / name), *flag], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs[name] = json.loads((tmp_path / name / "pose.json").read_text())
    junction = outs["checked"]["junction"]
    assert junction["kept"] and junction["band_px"] > 0 and junction["residual_after"] < junction["residual_before"]
    assert "junction" not in outs["unchecked"]
    assert M.mspd(Pose(outs["checked"]["R"], outs["checked"]["t"]), truth, pts, camera.K) < 1.0
    assert M.mspd(Pose(outs["unchecked"]["R"], outs["unchecked"]["t"]), truth, pts, camera.K) > 10.0


def test_fine_estimator_options(lmo_models):
    from finepose import FineposeError
    from finepose.fine.estimator import FineEstimator

    est = FineEstimator(lmo_models, features="chamfer", hypotheses=False, segment_rounds=1)
    assert est.options["features"] == "chamfer"
    with pytest.raises(FineposeError, match="unknown option"):
        FineEstimator(lmo_models, feature="chamfer")
    with pytest.raises(FineposeError, match="features"):
        FineEstimator(lmo_models, features="sift")
    # Options as the command line gives them (strings, JSON values) take the keyword's type.
    est = FineEstimator(lmo_models, init_uncertainty="none", hypotheses="false", spread_deg="5", features="none")
    assert est.options == {"init_uncertainty": None, "hypotheses": False, "spread_deg": 5.0, "features": "none"}
    assert FineEstimator(lmo_models, init_uncertainty="30,0.2,0.1").options["init_uncertainty"] == (30.0, 0.2, 0.1)
    assert FineEstimator(lmo_models, init_uncertainty=[30, 0.2, 0.1]).options["init_uncertainty"] == (30.0, 0.2, 0.1)
    with pytest.raises(FineposeError, match="option hypotheses"):
        FineEstimator(lmo_models, hypotheses="maybe")
    with pytest.raises(FineposeError, match="option max_iterations"):
        FineEstimator(lmo_models, max_iterations="many")


def test_proxy_mesh_keeps_the_outline(renderer, camera, lmo_models):
    m = lmo_models[5]
    p = m.proxy()
    assert len(p.faces) < len(m.faces)
    pose = _truth(camera)
    a, b = renderer.render_mask(camera, m, pose), renderer.render_mask(camera, p, pose)
    assert np.logical_and(a, b).sum() / np.logical_or(a, b).sum() > 0.97


def test_rotation_log_and_exp_match_scipy():
    from finepose.geometry.pose import rotation_exp, rotation_log

    for v in ([0.0, 0.0, 0.0], [1e-8, 0, 0], [0.3, -0.2, 0.1], [0.0, 2.5, 1.0], [0.0, 0.0, np.pi - 1e-6]):
        R = Rotation.from_rotvec(v).as_matrix()
        np.testing.assert_allclose(rotation_exp(v), R, atol=1e-12)
        np.testing.assert_allclose(rotation_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-6)


def test_box_term_pulls_the_silhouette_to_the_visible_box(renderer, camera, lmo_models):
    """A segmentation that is too tight (eroded by 3 px) makes the contour fit push the model away;
    the true visible box holds its size and so its depth."""
    import cv2

    model = lmo_models[6]
    truth = _truth(camera)
    mask = _mask(renderer, camera, model, truth)
    ys, xs = np.nonzero(mask)
    box = (float(xs.min()), float(ys.min()), float(np.ptp(xs)), float(np.ptp(ys)))
    tight = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    ev = gather_evidence(tight, None, 120)
    start = _turned(truth, 4.0)
    without = lm_icp(renderer, camera, model, start, ImageEvidence.from_contour(ev.dense))
    with_box = lm_icp(renderer, camera, model, start, ImageEvidence.from_contour(ev.dense), box=box)
    dz_without = abs(without.pose.t[2] - truth.t[2])
    dz_with = abs(with_box.pose.t[2] - truth.t[2])
    assert dz_without > 10.0  # the tight mask alone puts the model too far
    assert dz_with < 0.5 * dz_without


@pytest.mark.parametrize("obj_id", [6, 9])
def test_lm_icp_leaves_the_occluded_part_of_the_outline_free(renderer, camera, lmo_models, obj_id):
    """An occluder hides the left third of the object, and nothing says so: the straight cut in
    the mask is taken for outline. Residuals that put the model outside the observed outline fade
    (an occluder explains them), so the model keeps its size and place instead of sliding into the
    visible part."""
    model = lmo_models[obj_id]
    truth = _truth(camera)
    mask = _mask(renderer, camera, model, truth)
    xs = np.nonzero(mask)[1]
    visible = mask.copy()
    visible[:, : int(xs.min() + 0.35 * np.ptp(xs))] = False
    ev = ImageEvidence.from_contour(gather_evidence(visible, None, 120).dense)
    start = _turned(truth, 8.0)
    prior = (np.radians(20.0), 0.15 * model.diameter_mm, 0.1 * start.t[2])
    pts = model.eval_points()
    free = lm_icp(renderer, camera, model, start, ev, prior_sigma=prior)
    symmetric = lm_icp(renderer, camera, model, start, ev, prior_sigma=prior, outside_falloff=0.0)
    assert M.mspd(free.pose, truth, pts, camera.K) < 2.0
    assert M.mspd(symmetric.pose, truth, pts, camera.K) > 5.0


@pytest.mark.parametrize("obj_id", [5, 6])
def test_lm_icp_covers_a_mask_hemmed_in_by_objects_behind_it(renderer, camera, lmo_models, obj_id):
    """Other objects border three quarters of the outline, so it is flagged as possibly hidden;
    they lie behind, and the mask is whole. From a start 6% too far (the silhouette too small),
    the flagged stretches that the silhouette leaves uncovered push it outwards
    (``cover_occluded``) and the apparent size comes back; without that, the free quarter alone
    holds the pose and the depth stays off."""
    from tests.conftest import objects_behind

    model = lmo_models[obj_id]
    truth = _truth(camera)
    mask = _mask(renderer, camera, model, truth)
    behind = objects_behind(mask)  # the top quarter borders the background
    ev = gather_evidence(mask, None, 120, occluders=behind)
    assert 0.6 < ev.dense.occluded.mean() < 0.85
    start = _turned(Pose(truth.R, truth.t * 1.06 + np.array([4.0, -3.0, 0.0])), 6.0, shift=(0.0, 0.0, 0.0))
    prior = (np.radians(20.0), 0.15 * model.diameter_mm, 0.1 * start.t[2])
    pts = model.eval_points()
    fits = {cover: lm_icp(renderer, camera, model, start, ImageEvidence.from_contour(ev.dense, cover_occluded=cover),
                          prior_sigma=prior, hidden=ev.hidden) for cover in (True, False)}
    depth_err = {k: abs(f.pose.t[2] / truth.t[2] - 1.0) for k, f in fits.items()}
    assert M.mspd(fits[True].pose, truth, pts, camera.K) < 1.0
    assert depth_err[True] < 0.005
    assert depth_err[False] > 0.01


def test_box_aligned_pose_moves_the_projection_onto_the_box(camera, lmo_models):
    from finepose.fine.evidence import box_aligned_pose
    from finepose.geometry.projection import projected_box

    model = lmo_models[5]
    truth = _truth(camera)
    box = projected_box(truth, camera.K, model.vertices)
    start = Pose(truth.R, truth.t + np.array([30.0, -20.0, 0.0]))
    moved = projected_box(box_aligned_pose(camera, model, start, box), camera.K, model.vertices)
    np.testing.assert_allclose(moved, box, atol=1.5)  # perspective: a sideways move changes the outline a little
    # Occluded: only the right half is visible; the projection is moved just enough to hold it.
    half = [box[0] + 0.5 * box[2], box[1], 0.5 * box[2], box[3]]
    held = projected_box(box_aligned_pose(camera, model, start, half), camera.K, model.vertices)
    assert held[0] <= half[0] + 1.5 and held[0] + held[2] >= half[0] + half[2] - 1.5
    assert abs(held[1] - box[1]) < 1.5  # the full height is visible: centred vertically


def test_refine_lets_the_model_pass_under_known_occluders(renderer, camera, lmo_models):
    """The driller in front hides a fifth of the duck. Told where the driller is (its visible mask,
    as an instance segmentation gives it), refine treats the duck's outline along it as possibly
    hidden and lets the model extend under it; without that, the cut is taken for outline and the
    fit slides off."""
    from finepose.fine.evidence import hidden_region, pixel_values

    duck, driller = lmo_models[9], lmo_models[8]
    truth = _truth(camera)
    front = Pose(truth.R, truth.t + np.array([-50.0, -20.0, -150.0]))
    scene = renderer.render(camera, [(duck, truth), (driller, front)], rgb=True)
    visible, occluder = scene.mask == 1, scene.mask == 2
    whole = _mask(renderer, camera, duck, truth)
    assert 0.7 < visible.sum() / whole.sum() < 0.9
    ev = gather_evidence(visible, None, 120, occluders=occluder)
    along = hidden_region(occluder, visible)
    flagged = ev.dense.occluded
    assert flagged.any() and flagged.mean() < 0.5
    np.testing.assert_array_equal(flagged, pixel_values(along, ev.dense.points))
    start = _turned(truth, 8.0)
    pts = duck.eval_points()
    told = refine(scene.rgb, camera, duck, start, mask=visible, occluders=occluder, renderer=renderer)
    untold = refine(scene.rgb, camera, duck, start, mask=visible, renderer=renderer, junction_check=False)
    assert M.mspd(told.pose, truth, pts, camera.K) < 2.0
    assert M.mspd(untold.pose, truth, pts, camera.K) > 5.0
    bad = refine(scene.rgb, camera, duck, start, mask=visible, occluders=occluder[:100], renderer=renderer)
    assert not bad.ok and "occluders" in bad.failed


def test_junction_stretches_find_an_occluders_edge_running_on():
    """A box cut by a bar in front of it, taller than the box: the bar's edge runs on past the
    corners where the box's top and bottom end on it (T-junctions), so the stretch along it is
    flagged and the band beside it, outside the mask, is where the box may go on. The same mask
    with nothing beside it in the image has corners where every edge turns: nothing flagged."""
    from finepose.fine.evidence import EdgeMap, junction_occluders, junction_stretches

    image = np.full((200, 220, 3), 100, np.uint8)
    box = np.zeros((200, 220), bool)
    box[60:140, 40:130] = True
    bar = np.zeros_like(box)
    bar[30:175, 100:160] = True
    image[box] = (200, 180, 60)
    image[bar] = (30, 60, 160)
    visible = box & ~bar
    edges = EdgeMap(image)
    points, flags = junction_stretches(visible, edges)
    assert len(points) == len(flags) and flags.any()
    np.testing.assert_allclose(points[flags, 0], 99.5)  # the cut, along the bar's left edge
    assert points[flags, 1].min() < 64 and points[flags, 1].max() > 136
    band = junction_occluders(visible, edges)
    assert not (band & visible).any()
    ys, xs = np.nonzero(band)
    assert abs(xs.max() - (99 + 0.3 * np.sqrt(visible.sum()))) <= 1.5
    left = xs < 100  # round the stretch's ends only, above and below the box
    assert ((ys[left] < 60) | (ys[left] >= 140)).all() and (~left).sum() > 3 * left.sum()
    alone = np.full_like(image, 100)
    alone[visible] = (200, 180, 60)
    assert not junction_stretches(visible, EdgeMap(alone))[1].any()
    assert junction_occluders(visible, EdgeMap(alone)) is None


def test_refine_finds_an_occluder_nobody_segmented_by_its_junctions(renderer, camera, lmo_models):
    """The duck behind a blue bar that runs on above and below it, its mask given but not the
    bar's: the cut along the bar ends in T-junctions, so a second run lets the model pass under
    a band there, and its pose, whose shading one light explains far better, is kept — the fit
    the cut misled is 30 px off, the kept one within a pixel, as if told of the bar."""
    duck, pts, truth, image, visible, bar, start = _duck_behind_a_blue_bar(renderer, camera, lmo_models)
    misled = refine(image, camera, duck, start, mask=visible, renderer=renderer, junction_check=False)
    found = refine(image, camera, duck, start, mask=visible, renderer=renderer)
    told = refine(image, camera, duck, start, mask=visible, occluders=bar, renderer=renderer)
    assert "junction" not in misled.extra and M.mspd(misled.pose, truth, pts, camera.K) > 10.0
    junction = found.extra["junction"]
    assert junction["kept"] and junction["residual_after"] < 0.5 * junction["residual_before"]
    assert M.mspd(found.pose, truth, pts, camera.K) < 1.0 and M.mspd(told.pose, truth, pts, camera.K) < 1.0


def test_shading_admits_a_wider_slack_only_for_a_larger_gain():
    """The shading steps' rule: within the narrow IoU slack a 3% lower residual will do; giving up
    up to 0.01 of IoU takes a 15% lower one; more IoU given up, or no gain, never."""
    from finepose.fine.refine import (
        SHADING_DEPTH_GAIN, SHADING_DEPTH_IOU_SLACK, SHADING_DEPTH_WIDE_GAIN, SHADING_DEPTH_WIDE_SLACK, shading_admits,
    )

    tiers = [(SHADING_DEPTH_IOU_SLACK, SHADING_DEPTH_GAIN), (SHADING_DEPTH_WIDE_SLACK, SHADING_DEPTH_WIDE_GAIN)]
    assert (SHADING_DEPTH_IOU_SLACK, SHADING_DEPTH_GAIN, SHADING_DEPTH_WIDE_SLACK, SHADING_DEPTH_WIDE_GAIN) == (0.005, 0.03, 0.01, 0.15)
    assert shading_admits(tiers, 0.004, 9.6, 10.0)        # narrow slack, 4% lower
    assert not shading_admits(tiers, 0.004, 9.8, 10.0)    # 2% lower: too little
    assert not shading_admits(tiers, 0.008, 9.0, 10.0)    # wider slack, 10% lower: too little
    assert shading_admits(tiers, 0.008, 8.4, 10.0)        # wider slack, 16% lower
    assert not shading_admits(tiers, 0.012, 5.0, 10.0)    # past every slack
    assert shading_admits(tiers, -0.02, 9.6, 10.0)        # covers the mask better
    assert not shading_admits(tiers[:1], 0.008, 5.0, 10.0)


def test_orientation_agreement_on_a_step_edge():
    """A vertical step edge: gradients across it agree, along it and on flat ground do not."""
    from finepose.fine.evidence import EdgeMap

    image = np.full((120, 160, 3), 40, np.uint8)
    image[:, 80:] = 200
    edges = EdgeMap(image)
    on_edge = np.column_stack([np.full(40, 80), np.arange(40, 80)])
    flat = np.column_stack([np.full(40, 30), np.arange(40, 80)])
    across, along = np.tile([1.0, 0.0], (40, 1)), np.tile([0.0, 1.0], (40, 1))
    assert edges.orientation_agreement(on_edge, across) > 0.99
    assert edges.orientation_agreement(on_edge, -across) > 0.99  # contrast polarity does not count
    assert edges.orientation_agreement(on_edge, along) < 0.05
    assert edges.orientation_agreement(flat, across) == 0.0
    # Three pixels off the edge (the blurred edge reaches two): counted with the default 1 px
    # tolerance, not without it.
    assert edges.orientation_agreement(on_edge + [3, 0], across) > 0.99
    assert edges.orientation_agreement(on_edge + [3, 0], across, tolerance_px=0) == 0.0


def test_appearance_ranks_starts_whose_outlines_tie(renderer, camera):
    """A box with a painted stripe on its top and its bottom, off-centre the same way: turned 180
    deg about its long axis its outline is as it was and the stripe seen moves to the other side.
    The fit score cannot tell the two starts apart; the gradients of the stripe can."""
    import cv2
    import trimesh

    from finepose.fine.evidence import EdgeMap
    from finepose.fine.refine import gradient_agreement
    from tests.conftest import model_from_trimesh

    mesh = trimesh.creation.box(extents=(100.0, 60.0, 40.0))
    for _ in range(5):
        mesh = mesh.subdivide()
    v = mesh.vertices
    colors = np.full((len(v), 3), 0.85, np.float32)
    colors[(np.abs(v[:, 2]) > 19.9) & (v[:, 1] > 5) & (v[:, 1] < 20)] = (0.1, 0.2, 0.6)
    model = model_from_trimesh(mesh, name="striped box", vertex_colors=colors)
    truth = _truth(camera, Viewpoint(30, 50, 0, 600))
    flip = Pose(truth.R @ Rotation.from_rotvec([np.pi, 0, 0]).as_matrix(), truth.t)
    assert M.adds(flip, truth, model.eval_points()) < 3.0  # the same shape in the same place (sampled points)
    rng = np.random.default_rng(1)
    bg = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640, 3)).astype(np.float32), (0, 0), 8).astype(np.uint8)
    res = renderer.render(camera, [(model, truth)], rgb=True)
    image = np.where((res.mask > 0)[..., None], res.rgb, bg)
    edges = EdgeMap(image)
    assert gradient_agreement(renderer, camera, model, truth, edges) > gradient_agreement(renderer, camera, model, flip, edges) + 0.1
    for first, other in ((flip, truth), (truth, flip)):
        est = refine(image, camera, model, first, mask=res.mask > 0, other_starts=[other], features="none", hypotheses=False,
                     finalists=2, appearance=True)
        assert est.ok and M.rotation_error_deg(est.pose.R, truth.R) < 2.0


def test_depth_search_recovers_the_apparent_size(renderer, camera, lmo_models):
    """The duck at 1.2 m, its pose 3% too far (the outline moves by well under 2 px): the search
    over the translation's scale finds the depth to 0.5% from the mask alone, keeping the
    rotation and the projected centre; at the true depth it keeps the pose. Pixels marked hidden
    do not count: a mask cut by an occluder there still gives the true depth."""
    from finepose.fine.refine import depth_search

    duck = lmo_models[9]
    truth = _truth(camera, Viewpoint(60, 20, 5, 1200))
    mask = _mask(renderer, camera, duck, truth)
    far = Pose(truth.R, truth.t * 1.03)
    pose, before, after = depth_search(renderer, camera, duck, far, mask)
    assert after > before + 0.02
    assert abs(pose.t[2] / truth.t[2] - 1) < 0.005
    np.testing.assert_allclose(pose.R, truth.R)
    np.testing.assert_allclose(pose.t / np.linalg.norm(pose.t), truth.t / np.linalg.norm(truth.t), atol=1e-12)
    same, b, a = depth_search(renderer, camera, duck, truth, mask)
    assert a == b and same is truth
    ys, xs = np.nonzero(mask)
    hidden = np.zeros_like(mask, bool)
    hidden[:, int(np.median(xs)):] = True  # half of the object seen behind something
    cut = mask & ~hidden
    pose, _, told = depth_search(renderer, camera, duck, far, cut, hidden=hidden)
    assert abs(pose.t[2] / truth.t[2] - 1) < 0.005 and told > 0.97
    _, _, untold = depth_search(renderer, camera, duck, far, cut)  # the hidden half then counts against it
    assert untold < 0.7


def test_depth_profile_refits_at_each_depth(renderer, camera, lmo_models):
    """The duck small in the image (1.5 m), its pose 4% too far and turned by 3 deg: the depth
    profile refits the pose at depths around it and keeps the one whose silhouette overlaps the
    mask best, which is within 1% of the true depth; at the truth it keeps the pose, and a mask
    that no refit covers well (an IoU below ``min_iou``) leaves it alone."""
    from finepose.fine.evidence import gather_evidence
    from finepose.fine.lm_icp import ImageEvidence
    from finepose.fine.refine import depth_profile

    duck = lmo_models[9].proxy()
    truth = _truth(camera, Viewpoint(60, 20, 5, 1500))
    mask = _mask(renderer, camera, duck, truth)
    ys, xs = np.nonzero(mask)
    box = (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
    dense = ImageEvidence.from_contour(gather_evidence(mask, box, 120).dense)
    start = _turned(Pose(truth.R, truth.t * 1.04), 3.0, shift=(0.0, 0.0, 0.0))
    pose, before, after = depth_profile(renderer, camera, duck, start, dense, mask)
    assert after > before + 0.02
    assert abs(pose.t[2] / truth.t[2] - 1) < 0.01
    same, b, a = depth_profile(renderer, camera, duck, truth, dense, mask)
    assert same is truth and a == b
    kept, b, a = depth_profile(renderer, camera, duck, start, dense, mask, min_iou=0.9999)
    assert kept is start and a == b


def test_refine_restarts_when_the_silhouette_misses_the_mask(renderer, camera, lmo_models):
    """With a mask, the restart hypotheses run when the first fit's silhouette IoU with the mask
    is below ``hypothesis_iou`` (the fit-score gate held shut here), and only then."""
    from finepose.fine.refine import silhouette_iou

    duck = lmo_models[9]
    truth = _truth(camera, Viewpoint(200, -30, 0, 900))
    mask = _mask(renderer, camera, duck, truth)
    start = _turned(truth, 15.0, shift=(5.0, 5.0, 45.0))
    image = mask[..., None].repeat(3, 2).astype(np.uint8) * 200
    kw = dict(mask=mask, features="none", hypothesis_score=0.0, depth_search_frac=0.0, renderer=renderer)
    first = refine(image, camera, duck, start, hypothesis_iou=0.0, **kw)
    assert first.ok and "restarts_tried" not in first.extra
    iou = silhouette_iou(renderer, camera, duck.proxy(), first.pose, mask)
    for gate in (iou - 0.01, iou + 0.01):
        est = refine(image, camera, duck, start, hypothesis_iou=gate, **kw)
        assert est.extra.get("restarts_tried", False) == (gate > iou)
        if gate > iou:
            assert est.score >= first.score - 1e-9  # the first fit stays among the results


def test_ensemble_runs_each_source_where_its_fit_scores_below_the_gate(renderer, camera, lmo_models):
    """Where the ensemble's fit scores below ``source_fallback_score``, each single source runs
    too and the best-scoring run is returned, with every run's score and all their time; at or
    above it, or without a given mask, the ensemble's run alone."""
    from finepose.fine.ensemble import SOURCES

    duck = lmo_models[9]
    truth = _truth(camera, Viewpoint(200, -30, 0, 900))
    mask = _mask(renderer, camera, duck, truth)
    start = _turned(truth, 15.0, shift=(5.0, 5.0, 45.0))
    image = mask[..., None].repeat(3, 2).astype(np.uint8) * 200
    kw = dict(mask=mask, hypothesis_score=0.0, hypothesis_iou=0.0, local_search_deg=(), depth_search_frac=0.0,
              renderer=renderer)
    alone = refine(image, camera, duck, start, features="ensemble", source_fallback_score=0.0, **kw)
    assert alone.ok and "sources_tried" not in alone.extra
    under = refine(image, camera, duck, start, features="ensemble", source_fallback_score=alone.score, **kw)
    assert "sources_tried" not in under.extra and np.allclose(under.pose.R, alone.pose.R)
    singles = {f: refine(image, camera, duck, start, features=f, **kw) for f in SOURCES}
    over = refine(image, camera, duck, start, features="ensemble", source_fallback_score=alone.score + 0.01, **kw)
    tried = over.extra["sources_tried"]
    assert tried == pytest.approx({"ensemble": alone.score, **{f: e.score for f, e in singles.items()}})
    assert over.score == pytest.approx(max(tried.values()))
    won = max(singles.values(), key=lambda e: e.score) if over.score > alone.score else alone
    assert np.allclose(over.pose.R, won.pose.R) and np.allclose(over.pose.t, won.pose.t)
    assert over.time_s > under.time_s  # (not alone's: the first refinement in a process pays for compiling)
    unmasked = refine(image, camera, duck, start, features="ensemble", source_fallback_score=2.0, **{**kw, "mask": None})
    assert unmasked.ok and "sources_tried" not in unmasked.extra
    behind = Pose(start.R, start.t * np.array([1.0, 1.0, -1.0]))
    failed = refine(image, camera, duck, behind, features="ensemble", source_fallback_score=2.0, **kw)
    assert not failed.ok and "behind the camera" in failed.failed and "sources_tried" not in failed.extra


def test_local_rotation_starts_find_the_turn_back(renderer, camera, lmo_models):
    """A pose 8 deg off about one of the icosphere's axes: among the turned poses the one turned
    back is the truth itself, and it overlaps the true mask best."""
    from finepose.fine.refine import local_rotation_starts
    from finepose.geometry.viewpoint import icosphere_directions
    from scipy.spatial.transform import Rotation

    duck = lmo_models[9]
    truth = _truth(camera, Viewpoint(60, 20, 5, 900))
    mask = _mask(renderer, camera, duck, truth)
    axis = icosphere_directions(0)[3]
    off = Pose(Rotation.from_rotvec(np.radians(8.0) * axis).as_matrix() @ truth.R, truth.t)
    starts = local_rotation_starts(renderer, camera, duck, off, mask, keep=3)
    assert len(starts) == 3 and starts[0][0] > 0.99 and starts[0][0] >= starts[1][0] >= starts[2][0]
    assert M.rotation_error_deg(starts[0][1].R, truth.R) < 1e-4


def test_refine_local_search_runs_below_the_iou_gate_and_never_lowers_the_iou(renderer, camera, lmo_models):
    """The local search runs when the best fit's IoU with the mask is below ``hypothesis_iou``
    (here always), not when it is off; what it adds counts only with a better IoU."""
    from finepose.fine.refine import silhouette_iou

    duck = lmo_models[9]
    truth = _truth(camera, Viewpoint(200, -30, 0, 900))
    mask = _mask(renderer, camera, duck, truth)
    start = _turned(truth, 15.0, shift=(5.0, 5.0, 45.0))
    image = mask[..., None].repeat(3, 2).astype(np.uint8) * 200
    kw = dict(mask=mask, features="none", hypotheses=False, depth_search_frac=0.0, renderer=renderer, hypothesis_iou=1.01)
    off = refine(image, camera, duck, start, local_search_deg=(), **kw)
    on = refine(image, camera, duck, start, **kw)
    assert "local_search_tried" not in off.extra and on.extra["local_search_tried"]
    iou = lambda e: silhouette_iou(renderer, camera, duck.proxy(), e.pose, mask)  # noqa: E731
    assert iou(on) >= iou(off) - 1e-9


def test_extra_outline_holds_the_masks_other_pieces_and_holes():
    """A mask in two pieces (a band in front cuts a bar), the larger with a window: the smaller
    piece's outer boundary comes back labelled 0, the window's boundary labelled 1, points about
    ``spacing_px`` apart, flagged occluded only along the band (and nowhere without occluders)."""
    from finepose.fine.evidence import extra_outline
    from finepose.render.contour import signed_area

    mask = np.zeros((100, 160), bool)
    mask[40:60, 10:150] = True
    mask[45:55, 30:50] = False  # a window in the larger piece
    band = np.zeros_like(mask)
    band[:, 100:106] = True
    visible = mask & ~band
    ev = gather_evidence(visible, None, 120, occluders=band)
    (contour, labels) = extra_outline(ev, 2.0)
    piece, hole = labels == 0, labels == 1
    assert set(np.unique(labels)) == {0.0, 1.0}
    assert contour.points[piece, 0].min() > 105 and contour.points[hole, 0].max() < 51
    assert signed_area(contour.points[piece]) > 0 > signed_area(contour.points[hole])
    assert abs(piece.sum() - 2 * (44 + 20) / 2.0) <= 2 and abs(hole.sum() - 2 * (20 + 10) / 2.0) <= 3
    near_band = contour.points[:, 0] < 108.5
    np.testing.assert_array_equal(contour.occluded, piece & near_band)
    assert extra_outline(ev, 2.0, holes=False)[1].max() == 0
    assert not extra_outline(gather_evidence(visible, None, 120), 2.0)[0].occluded.any()
    left = mask & (np.arange(160) < 100)[None, :]
    assert set(np.unique(extra_outline(gather_evidence(left, None, 120), 2.0)[1])) == {1.0}  # the window alone
    solid = np.zeros_like(mask)
    solid[40:60, 10:90] = True
    assert extra_outline(gather_evidence(solid, None, 120), 2.0) is None


def test_unfaded_finish_takes_the_last_degree_and_waits_for_a_close_fit(renderer, camera, lmo_models):
    """The ape with a bar in front of it, the start 15 deg / 0.1 / 0.05 off: the fit ends about a
    degree off, the residuals that put its silhouette outside the mask faded (they might be under
    something in front); the unfaded finish (default ``unfaded_finish_iterations``), run only once
    the silhouette covers the mask closely, weighs both sides alike and takes it to the truth. A
    fit that covers the mask poorly is left as it is."""
    ape = lmo_models[1]
    pts = ape.eval_points()
    truth, res, bar, start = _behind_a_bar(renderer, camera, ape, 9, 8)
    full = res.mask > 0
    # (The shading finish and the T-junction check, which alone would take it there too, are left out.)
    fits = {n: refine(res.rgb, camera, ape, start, mask=full & ~bar, occluders=bar, renderer=renderer, unfaded_finish_iterations=n,
                      shading_finish_deg=(), junction_check=False) for n in (0, 10)}
    assert M.rotation_error_deg(fits[0].pose.R, truth.R) > 1.0 and M.mspd(fits[0].pose, truth, pts, camera.K) > 0.8
    assert M.rotation_error_deg(fits[10].pose.R, truth.R) < 0.4 and M.mspd(fits[10].pose, truth, pts, camera.K) < 0.4
    finish = fits[10].extra["unfaded_finish"]
    assert finish["iou_after"] > finish["iou_before"] >= 0.9
    gated = refine(res.rgb, camera, ape, start, mask=full & ~bar, occluders=bar, renderer=renderer, unfaded_finish_min_iou=1.01)
    assert "unfaded_finish" not in gated.extra


def test_shading_residual_needs_no_light_and_no_colours(renderer, camera, lmo_models):
    """The image departs least from the model lit by the best-fitting light at the true pose:
    for the duck's colours and for a plain box of an unknown flat colour, under lights the
    residual is not told of; a few degrees' turn about any axis shows in it. Hidden pixels, and
    with a mask the pixels outside it, do not count."""
    import trimesh

    from finepose.fine.refine import shading_residual
    from tests.conftest import model_from_trimesh

    box = trimesh.creation.box(extents=(90.0, 60.0, 40.0))
    plain = model_from_trimesh(box.subdivide().subdivide(), name="plain box")
    rng = np.random.default_rng(3)
    for model, colour in ((lmo_models[9], None), (plain, (0.8, 0.35, 0.2))):
        assert model.has_color == (colour is None)
        truth = _truth(camera, Viewpoint(35, 40, 10, 600))
        light = (rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.9), 1.0)
        res = renderer.render(camera, [(model, truth)], rgb=True, light_dir=light, ambient=0.4,
                              colors=[colour] if colour else None)
        at_truth = shading_residual(renderer, camera, model, truth, res.rgb)
        # (The renderer's light is two-sided, |n . l|; the fit's linear: not 0 even at the truth.)
        assert at_truth < (3.0 if colour is None else 9.0)
        for axis in np.eye(3):
            turned = Pose(Rotation.from_rotvec(np.radians(5.0) * axis).as_matrix() @ truth.R, truth.t)
            assert shading_residual(renderer, camera, model, turned, res.rgb) > 1.15 * at_truth
        # A stripe painted over the object, then declared hidden: the residual ignores it.
        painted = res.rgb.copy()
        ys, xs = np.nonzero(res.mask)
        stripe = np.zeros(res.mask.shape, bool)
        stripe[:, int(np.median(xs)) - 6:int(np.median(xs)) + 6] = True
        painted[stripe] = (0, 255, 0)
        assert shading_residual(renderer, camera, model, truth, painted) > at_truth + 5.0
        assert shading_residual(renderer, camera, model, truth, painted, hidden=stripe) == pytest.approx(at_truth, abs=1.0)
        # With the object's mask, only its pixels count: something in front that no occluder mask
        # tells of (the stripe outside the mask) is left out too.
        visible = (res.mask > 0) & ~stripe
        assert shading_residual(renderer, camera, model, truth, painted, mask=visible) == pytest.approx(at_truth, abs=1.0)


def test_shading_finish_turns_what_the_outline_leaves(renderer, camera, lmo_models):
    """The ape under a light from the side, the start turned 5 deg about the axis (of 12) that
    keeps its silhouette best (IoU 0.98 with the mask): the contour fit stays ~5 deg off; the
    shading finish (the default ``shading_finish_deg``) aligns the fit turned 6 deg about the axis
    whose turn keeps the outline best and keeps it, its shading explained by one light 3% better
    or more: within 1.5 deg. Gated off (``shading_finish_min_iou`` above 1) it runs nothing."""
    from finepose.fine.refine import local_rotation_starts

    ape = lmo_models[1]
    pts = ape.eval_points()
    rng = np.random.default_rng(10)
    vp = Viewpoint(float(rng.uniform(0, 360)), float(rng.uniform(-30, 80)), float(rng.uniform(-30, 30)), 900.0)
    truth = viewpoint_to_pose(vp, ray=camera.pixel_rays([[320.0, 240.0]])[0])
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.9), 1.0])
    res = renderer.render(camera, [(ape, truth)], rgb=True, light_dir=light, ambient=float(rng.uniform(0.25, 0.6)))
    mask = res.mask > 0
    iou, start = local_rotation_starts(renderer, camera, ape.proxy(), truth, mask, None, (5.0,), 1)[0]
    assert iou > 0.97
    kw = dict(mask=mask, renderer=renderer, hypotheses=False, local_search_deg=())
    fits = {d: refine(res.rgb, camera, ape, start, shading_finish_deg=d, **kw) for d in ((), (6.0,))}
    assert M.rotation_error_deg(fits[()].pose.R, truth.R) > 3.0
    assert M.rotation_error_deg(fits[(6.0,)].pose.R, truth.R) < 1.5 and M.mspd(fits[(6.0,)].pose, truth, pts, camera.K) < 1.0
    finish = fits[(6.0,)].extra["shading_finish"]
    assert finish["kept"] and finish["residual_probe"] < 0.95 * finish["residual_before"]
    assert "shading_finish" not in fits[()].extra
    assert "shading_finish" not in refine(res.rgb, camera, ape, start, shading_finish_min_iou=1.01, **kw).extra


def test_shading_depth_probe_refits_held_depths_for_small_plain_objects(renderer, camera, lmo_models):
    """``depth_refits`` holds each refit at its depth (2, 4, 6% nearer and farther) while the rest
    follows; the shading depth probe runs them for a small mask of a model without colours only,
    and leaves a right fit as it is (no refit explains the shading 3% better)."""
    import trimesh

    from finepose.fine.refine import depth_refits
    from tests.conftest import model_from_trimesh

    box = model_from_trimesh(trimesh.creation.box(extents=(75.0, 90.0, 54.0)).subdivide().subdivide(), name="plain brick")
    truth = _truth(camera, Viewpoint(40, 35, 10, 1200))
    res = renderer.render(camera, [(box, truth)], rgb=True, light_dir=(0.5, 0.3, 1.0), ambient=0.4, colors=[(0.8, 0.3, 0.2)])
    mask = res.mask > 0
    assert mask.sum() < 2500
    ev = gather_evidence(mask, None, 120)
    refits = depth_refits(renderer, camera, box, truth, ImageEvidence.from_contour(ev.dense))
    scales = [p.t[2] / truth.t[2] for p in refits]
    np.testing.assert_allclose(scales, np.exp([-0.02, 0.02, -0.04, 0.04, -0.06, 0.06]), rtol=2e-3)
    kw = dict(mask=mask, renderer=renderer)
    est = refine(res.rgb, camera, box, truth, **kw)
    assert est.extra["shading_depth"]["kept"] is False
    assert M.rotation_error_deg(est.pose.R, truth.R) < 1.0 and abs(est.pose.t[2] / truth.t[2] - 1) < 0.005
    assert "shading_depth" not in refine(res.rgb, camera, box, truth, shading_depth_px=0, **kw).extra
    assert "shading_depth" not in refine(res.rgb, camera, box, truth, shading_depth_px=int(mask.sum()), **kw).extra
    duck = lmo_models[9]
    dres = renderer.render(camera, [(duck, truth)], rgb=True)
    assert "shading_depth" not in refine(dres.rgb, camera, duck, truth, mask=dres.mask > 0, renderer=renderer).extra


def test_lm_icp_median_is_numpys():
    from finepose.fine.lm_icp import _median

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 119, 120, 241):
        for _ in range(50):
            x = np.abs(rng.normal(size=n)) * rng.uniform(0.1, 10.0)
            assert _median(x) == float(np.median(x))


def test_window_iou_counts_silhouette_far_outside_the_mask_at_its_weight():
    """A 20 x 20 px mask and a silhouette that also covers the 10 columns beside it: the columns
    more than 3 px from the mask (7 of the 10) count ``far_weight`` in the union."""
    from types import SimpleNamespace

    from finepose.fine.evidence import Evidence
    from finepose.fine.refine import window_iou

    mask = np.zeros((40, 60), bool)
    mask[10:30, 10:30] = True
    sil = np.zeros((30, 40), np.uint8)  # a window render whose top-left pixel is (5, 5)
    sil[5:25, 5:35] = 1
    res = SimpleNamespace(mask=sil)
    far = Evidence(mask, None, None, None).far_outside
    assert far[20, 33] and not far[20, 32] and not mask[20, 30:33].any()
    assert window_iou(res, (5, 5), mask) == pytest.approx(400 / 600)
    assert window_iou(res, (5, 5), mask, far=far, far_weight=0.5) == pytest.approx(400 / (600 - 0.5 * 140))
    assert window_iou(res, (5, 5), mask, far=far, far_weight=1.0) == pytest.approx(400 / 600)


def test_fit_score_forgives_a_hidden_region_only_for_a_given_mask(renderer, camera, box_model):
    """A box whose right third something unsegmented hides: at the true pose the score's overlap
    counts the silhouette far outside the mask at half weight when the mask was given (an
    instance segmentation's), at full weight when refine segmented it itself; the IoU is the same."""
    from finepose.fine.evidence import EdgeMap
    from finepose.fine.refine import FAR_OUTSIDE_WEIGHT, _fit

    truth = Pose.from_rotvec([0.5, 0.6, 0.2], [0.0, 0.0, 600.0])
    whole = _mask(renderer, camera, box_model, truth)
    xs = np.nonzero(whole)[1]
    mask = whole & (np.arange(whole.shape[1]) < xs.min() + 0.65 * np.ptp(xs))[None, :]
    image = mask[..., None].repeat(3, 2).astype(np.uint8) * 200
    edges = EdgeMap(image)
    scores = {}
    for given in (False, True):
        ev = gather_evidence(mask, None, 120, given=given)
        score, iou, sup, _ = _fit(renderer, camera, box_model.proxy(), truth, ev, edges)
        assert iou == pytest.approx(mask.sum() / whole.sum(), abs=0.01)
        far = (whole & ev.far_outside).sum()
        want = mask.sum() / (whole.sum() - (1 - FAR_OUTSIDE_WEIGHT) * far) if given else iou
        assert score == pytest.approx(0.5 * (want + sup), abs=1e-9)
        scores[given] = score
    assert scores[True] > scores[False] + 0.05
