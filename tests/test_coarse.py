import subprocess
import sys
import time

import numpy as np
import pytest

from finepose import FineposeError
from finepose.coarse import Library, build_library, coarse_hypotheses, exemplar_pose
from finepose.evaluate import metrics as M
from finepose.geometry import Viewpoint, viewpoint_to_pose


@pytest.fixture(scope="module")
def small_library(lmo_models, renderer):
    return build_library({k: lmo_models[k] for k in (1, 5, 9)}, renderer, views="ico2")


def test_library_round_trip(tmp_path, small_library):
    path = small_library.save(tmp_path / "lib.npz")
    t0 = time.perf_counter()
    back = Library.load(path)
    assert time.perf_counter() - t0 < 1.0
    assert back.object_ids == [1, 5, 9] and len(back) == len(small_library) == 3 * 89
    np.testing.assert_array_equal(back.lda_w, small_library.lda_w)
    assert set(back.colors) == {1, 5, 9} and back.names[5] == "obj_000005"
    # A file of this format missing one of its arrays: named, not a KeyError from inside NumPy.
    z = dict(np.load(path, allow_pickle=False))
    del z["colour_layouts"]
    np.savez(tmp_path / "partial.npz", **z)
    with pytest.raises(FineposeError, match="lacks colour_layouts"):
        Library.load(tmp_path / "partial.npz")


def test_library_models_of_another_unit_are_refused(small_library, lmo_root):
    """The library's models at its own scale load; the same folder read at 1000x (a library built
    from metre meshes given a folder of mm ones) is a one-line error, not objects 1000x too big."""
    from dataclasses import replace

    assert sorted(small_library.load_models(lmo_root / "models")) == [1, 5, 9]
    with pytest.raises(FineposeError, match="models in another unit"):
        replace(small_library, models_scale=1000.0).load_models(lmo_root / "models")


def test_library_errors(tmp_path):
    with pytest.raises(FineposeError, match="no such library"):
        Library.load(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(FineposeError, match="not a finepose library"):
        Library.load(bad)
    with pytest.raises(FineposeError, match="--views"):
        from finepose.coarse import viewpoint_set

        viewpoint_set("dense", 500.0)


def test_exemplar_pose_fills_the_box(renderer, camera, lmo_models, small_library):
    """Translation from a box through K: the exemplar's pose puts the silhouette in that box (exactly
    without roll; a turned silhouette's box is not the turned box, so loosely with one)."""
    for e in (0, 40, 200):
        obj = int(small_library.obj_ids[e])
        box = (300.0, 180.0, 90.0, 70.0)
        for roll, tol_side, tol_px in ((0.0, 0.04, 2.5), (20.0, 0.15, 12.0)):
            pose = exemplar_pose(small_library, e, roll, camera, box)
            mask = renderer.render_mask(camera, lmo_models[obj], pose)
            ys, xs = np.nonzero(mask)
            side = max(np.ptp(xs), np.ptp(ys)) + 1
            assert side == pytest.approx(90.0, rel=tol_side)
            assert (xs.min() + xs.max() + 1) / 2 == pytest.approx(345.0, abs=tol_px)
            assert (ys.min() + ys.max() + 1) / 2 == pytest.approx(215.0, abs=tol_px)


def test_identification_and_coarse_pose_on_a_render(renderer, camera, lmo_models, small_library):
    ok_obj, view_err = 0, []
    cases = [(9, Viewpoint(130, 35, 20, 700)), (5, Viewpoint(250, 20, -20, 800)), (1, Viewpoint(40, 50, 10, 600))]
    for obj, vp in cases:
        truth = viewpoint_to_pose(vp, ray=camera.pixel_rays([[330.0, 230.0]])[0])
        res = renderer.render(camera, [(lmo_models[obj], truth)], rgb=True, ambient=0.45)
        ys, xs = np.nonzero(res.mask)
        box = (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
        hyps = coarse_hypotheses(small_library, res.rgb, camera, box, top_k=5)
        assert hyps and hyps[0].score >= hyps[-1].score
        ok_obj += hyps[0].obj_id == obj
        best = min(M.rotation_error_deg(h.pose.R, truth.R) for h in hyps if h.obj_id == obj)
        view_err.append(best)
        assert hyps[0].pose.t[2] == pytest.approx(truth.t[2], rel=0.15)
    assert ok_obj >= 2
    assert np.median(view_err) < 25.0


def test_box_tier_estimators(tmp_path, lmo_models, renderer):
    from finepose.data.synth import SynthConfig, generate
    from finepose.evaluate.bench import EvalConfig, run_eval

    root = generate({k: lmo_models[k] for k in (1, 9)}, tmp_path / "syn", SynthConfig(scenes=1, images_per_scene=3, objects=(2, 2)), renderer)
    lib = build_library({k: lmo_models[k] for k in (1, 9)}, renderer, views="ico2").save(tmp_path / "lib.npz")
    ne = run_eval(EvalConfig(dataset=str(root), estimator="nearest-exemplar", tier="box", options={"library": str(lib)}))
    pl = run_eval(EvalConfig(dataset=str(root), estimator="pipeline", tier="box", oracle_mask=True, options={"library": str(lib)}))
    assert not ne.summary["failures"] and not pl.summary["failures"]
    assert ne.summary["metrics"]["coarse_within_20deg"] is not None
    assert ne.summary["metrics"]["classification_accuracy"] == 1.0
    assert pl.summary["metrics"]["ar_mspd"] >= ne.summary["metrics"]["ar_mspd"]


def test_library_build_command(tmp_path, lmo_root):
    out = tmp_path / "lib.npz"
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "library", "build", "--models", str(lmo_root / "models_eval"),
                        "--views", "ico1", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert Library.load(out).object_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "library", "build", "--models", str(lmo_root / "models_eval"),
                        "--crop-px", "50", "--out", str(tmp_path / "x.npz")], capture_output=True, text=True)
    assert r.returncode == 2 and "--crop-px" in r.stderr
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "library", "build", "--models", str(lmo_root / "models_eval"),
                        "--joint-step-deg", "0", "--out", str(tmp_path / "x.npz")], capture_output=True, text=True)
    assert r.returncode == 2 and "--joint-step-deg" in r.stderr and not (tmp_path / "x.npz").exists()


def test_library_build_command_with_urdf_models(tmp_path):
    from finepose.demo import demo_data_dir

    out = tmp_path / "art.npz"
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "library", "build", "--models",
                        str(demo_data_dir().parent / "articulated" / "scissors"), "--views", "ico1", "--joint-step-deg", "15",
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lib = Library.load(out)
    # The pivot's 45 deg in three parts: every view at 7.5, 22.5 and 37.5 deg.
    assert sorted({round(float(np.degrees(v)), 1) for v in lib.joint_values[:, 0]}) == [7.5, 22.5, 37.5]
    values, counts = np.unique(lib.joint_values[:, 0], return_counts=True)
    assert len(set(counts)) == 1 and list(lib.joint_names.values()) == [["pivot"]]


def test_masked_query_on_clutter(renderer, camera, lmo_models, small_library):
    """On a cluttered background, cutting the object out (as exemplars are rendered on black) finds
    the right view; GrabCut from the box alone gives a usable mask."""
    import cv2

    from finepose.coarse.identify import segment_in_box

    rng = np.random.default_rng(3)
    bg = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640, 3)).astype(np.float32), (0, 0), 2).astype(np.uint8)
    e = 120
    obj = int(small_library.obj_ids[e])
    truth = viewpoint_to_pose(Viewpoint(float(small_library.azimuth_deg[e]), float(small_library.elevation_deg[e]), 0.0, 700.0))
    res = renderer.render(camera, [(lmo_models[obj], truth)], rgb=True, ambient=0.45)
    image = np.where((res.mask > 0)[..., None], res.rgb, bg)
    ys, xs = np.nonzero(res.mask)
    box = (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
    seg = segment_in_box(image, box)
    true = res.mask > 0
    assert np.logical_and(seg, true).sum() / np.logical_or(seg, true).sum() > 0.7
    with_mask = coarse_hypotheses(small_library, image, camera, box, obj_ids=[obj], top_k=1, mask=true)[0]
    assert M.rotation_error_deg(with_mask.pose.R, truth.R) < 15.0


def test_hog_features_match_scikit_image():
    """The stacked HOG is scikit-image's HOG (the library's exemplars and old files rely on it)."""
    import cv2
    from skimage.feature import hog

    from finepose.coarse import hog_features

    rng = np.random.default_rng(0)
    disc = np.zeros((64, 64), np.uint8)
    cv2.circle(disc, (30, 33), 21, 255, -1)  # horizontal leftward gradients: the 180 deg wrap
    crops = [rng.integers(0, 256, (64, 64), dtype=np.uint8) for _ in range(6)] + [disc, np.zeros((64, 64), np.uint8)]
    stacked = hog_features(np.stack(crops))
    for crop, got in zip(crops, stacked):
        want = hog(crop, orientations=9, pixels_per_cell=(8, 8), cells_per_block=(2, 2), block_norm="L2-Hys")
        np.testing.assert_allclose(got, want, atol=1e-6)
        np.testing.assert_array_equal(hog_features(crop), got)
    odd = rng.integers(0, 256, (67, 61), dtype=np.uint8)  # partial cells are left out
    np.testing.assert_allclose(hog_features(odd), hog(odd, 9, (8, 8), (2, 2), "L2-Hys"), atol=1e-6)


def test_box_search_finds_the_hidden_part(renderer, camera, lmo_models, small_library):
    """An object whose top fifth is hidden: its visible box is too small for the exemplars, and
    the best hypothesis in it is a wrong view; searching the boxes around it finds the whole
    object's box, the view and the depth."""
    from finepose.coarse.identify import box_variants
    from finepose.propose.proposal import mask_box

    box = (100.0, 50.0, 80.0, 40.0)
    variants = box_variants(box)
    assert len(variants) == 13 and variants[0] == box
    assert (80.0, 50.0, 100.0, 40.0) in variants and (100.0, 50.0, 72.0, 40.0) in variants  # left side out, right in
    assert (80.0, 40.0, 100.0, 50.0) in variants  # the top left corner out
    good = {False: 0, True: 0}
    for e in (0, 57, 114, 171, 228):
        obj = int(small_library.obj_ids[e])
        vp = Viewpoint(float(small_library.azimuth_deg[e]), float(small_library.elevation_deg[e]), 0.0, 700.0)
        truth = viewpoint_to_pose(vp, ray=camera.pixel_rays([[330.0, 230.0]])[0])
        res = renderer.render(camera, [(lmo_models[obj], truth)], rgb=True, ambient=0.45)
        x, y, w, h = mask_box(res.mask > 0)
        visible = (res.mask > 0) & (np.arange(480)[:, None] >= y + 0.2 * h)
        image = res.rgb.copy()
        image[(res.mask > 0) & ~visible] = 128  # the occluder
        for search in (False, True):
            best = coarse_hypotheses(small_library, image, camera, mask_box(visible), obj_ids=[obj], top_k=1,
                                     mask=visible, box_search=search)[0]
            good[search] += bool(abs(best.pose.t[2] - truth.t[2]) < 0.05 * truth.t[2]
                                 and M.rotation_error_deg(best.pose.R, truth.R) < 20.0)
    assert good[True] >= 4 and good[False] <= 2, good


def test_colour_cells_keep_the_black_out():
    """A cell's colour is the mean of the masked pixels only: cells the mask half covers keep the
    object's colour, not a blend with the black around it; the cover is the masked share."""
    import cv2

    from finepose.coarse.library import cells_to_lab, colour_cells

    rgb = np.zeros((1, 64, 64, 3), np.uint8)
    rgb[0, :, :32] = (200, 30, 40)
    rgb[0, :, 32:] = (20, 60, 220)
    mask = np.zeros((1, 64, 64), np.uint8)
    mask[0, 10:54, 6:58] = 255  # edges at 6 and 58 cut cells of 4 px in half; 10 and 54 do not
    cells = colour_cells(rgb, mask, 16)
    assert cells.shape == (1, 16, 16, 4)
    lab = cells_to_lab(cells)[0].reshape(16, 16, 4)

    def lab_of(c):
        return cv2.cvtColor(np.array([[c]], np.float32) / 255.0, cv2.COLOR_RGB2Lab)[0, 0]

    np.testing.assert_allclose(lab[5, 1, :3], lab_of((200, 30, 40)), atol=1e-3)  # half covered (x 4..7)
    np.testing.assert_allclose(lab[5, 14, :3], lab_of((20, 60, 220)), atol=1e-3)  # half covered (x 56..59)
    np.testing.assert_allclose(lab[5, 6, :3], lab_of((200, 30, 40)), atol=1e-3)
    assert lab[5, 1, 3] == pytest.approx(0.5) and lab[5, 6, 3] == pytest.approx(1.0) and lab[0, 6, 3] == 0.0
    # Any crop size: cells by area resampling where the crop is not a whole number of cells.
    odd = colour_cells(rgb[:, :60, :60], mask[:, :60, :60], 16)
    assert odd.shape == (1, 16, 16, 4) and 0.0 <= odd[..., 3].min() and odd[..., 3].max() <= 1.0 + 1e-6


def test_colour_layout_distance():
    """Zero for a layout against itself, larger for swapped colours than for a small change, and the
    largest found for layouts that share no covered cell; lightness counts as weighted."""
    from finepose.coarse.identify import colour_layout_distance

    rng = np.random.default_rng(1)
    a = np.concatenate([rng.uniform(-60, 60, (1, 64, 3)), np.ones((1, 64, 1))], axis=-1).astype(np.float32)
    a[0, :32, 3] = 0.0  # half the cells uncovered
    near = a.copy()
    near[..., 1:3] += 2.0
    swapped = a.copy()
    swapped[0, 32:, :3] = a[0, 32:, :3][::-1]
    apart = a.copy()
    apart[..., 3] = 1.0 - a[..., 3]
    lighter = a.copy()
    lighter[..., 0] += 10.0
    d = colour_layout_distance(a, np.concatenate([a, near, swapped, apart, lighter]))[0]
    assert d[0] == pytest.approx(0.0, abs=1e-3) and d[1] == pytest.approx(8.0, rel=1e-4)
    assert d[2] > 10 * d[1] and d[3] == pytest.approx(d.max()) and d[4] == pytest.approx(0.0, abs=1e-3)
    assert colour_layout_distance(a, lighter, lightness_weight=1.0)[0, 0] == pytest.approx(100.0, rel=1e-4)


def test_colour_layout_finds_the_view_and_roll(renderer, camera, lmo_models, small_library):
    """The colour layout alone (no HOG, no silhouette IoU) ranks a view within 20 deg of the truth
    first for a coloured object seen at a library view turned in the image plane."""
    found = 0
    for e in (200, 215, 230):  # the duck (obj 9): yellow with an orange beak
        obj = int(small_library.obj_ids[e])
        truth = viewpoint_to_pose(Viewpoint(float(small_library.azimuth_deg[e]), float(small_library.elevation_deg[e]), 30.0, 700.0),
                                  ray=camera.pixel_rays([[320.0, 240.0]])[0])
        res = renderer.render(camera, [(lmo_models[obj], truth)], rgb=True, ambient=0.45)
        ys, xs = np.nonzero(res.mask)
        box = (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
        best = coarse_hypotheses(small_library, res.rgb, camera, box, obj_ids=[obj], top_k=1, mask=res.mask > 0,
                                 appearance_weight=0.0, iou_weight=0.0, colour_layout_weight=1.0)[0]
        found += M.rotation_error_deg(best.pose.R, truth.R) < 20.0
    assert found >= 2


def test_silhouette_fit_tells_an_object_from_other_shapes(renderer, camera, lmo_models, small_library):
    """A rendered object's mask, turned by a roll, is outlined by one of its views (IoU above 0.75 at the library's 32 px);
    shapes no view shows (a thin bar, a ring) and an empty mask fit poorly. The pipeline refines
    proposals in the order of score x fit ** 2, so the object's region goes before an equally
    strong ring."""
    import cv2

    from finepose.coarse.identify import silhouette_fit
    from finepose.pipeline import PipelineOptions, _plan
    from finepose.propose.proposal import Proposal, mask_box

    truth = viewpoint_to_pose(Viewpoint(70.0, 30.0, 30.0, 700.0))
    obj = renderer.render_mask(camera, lmo_models[9], truth) > 0
    fit_obj = silhouette_fit(small_library, obj, mask_box(obj))
    assert fit_obj > 0.75  # 32 px crops, views ~20 deg apart
    assert silhouette_fit(small_library, obj, mask_box(obj), obj_ids=[9]) == pytest.approx(fit_obj)
    bar = np.zeros_like(obj)
    bar[200:212, 200:420] = True
    ring = cv2.circle(np.zeros(obj.shape, np.uint8), (320, 240), 80, 1, thickness=14) > 0
    for other in (bar, ring):
        assert silhouette_fit(small_library, other, mask_box(other)) < 0.5 * fit_obj
    assert silhouette_fit(small_library, np.zeros_like(obj), (0.0, 0.0, 1.0, 1.0)) == 0.0
    models = {k: lmo_models[k] for k in (1, 5, 9)}
    props = [Proposal(ring, mask_box(ring), 10.0, [(9, 1.0)]), Proposal(obj, mask_box(obj), 9.0, [(9, 1.0)])]
    for power, first in ((2.0, obj), (0.0, ring)):
        plan = _plan(props, small_library, models, PipelineOptions(plan_fit_power=power, max_refine=1))
        assert len(plan) == 1 and plan[0][0].mask is first


def _table_scene(model, distance_mm=900.0, elevation_deg=40.0, xy_mm=(0.0, 0.0), k=0, turn_deg=30.0):
    """(table plane, pose) of ``model`` resting in its k-th resting pose at ``xy_mm`` on a table
    seen from ``elevation_deg`` at ``distance_mm``."""
    from finepose.coarse.plane import SupportPlane
    from finepose.geometry import Pose
    from finepose.models.resting import resting_poses

    world = viewpoint_to_pose(Viewpoint(20.0, elevation_deg, 0.0, distance_mm))  # world (table, +z up) -> camera
    rest = Pose.from_matrix(resting_poses(model).transforms[k])
    place = Pose.from_rotvec(np.array([0.0, 0.0, np.radians(turn_deg)]), [xy_mm[0], xy_mm[1], 0.0])
    return SupportPlane.from_world(world.R, world.t), world @ place @ rest


def test_plane_misfit_of_resting_floating_and_tilted_poses(box_model):
    """A box resting on the table fits it (no depth misfit, no tilt); moved 20% farther along its
    ray it misfits by log 1.2; turned 15 deg about a horizontal axis it tilts by 15 deg."""
    from finepose.coarse.plane import plane_misfit, resting_shape
    from finepose.geometry import Pose

    plane, pose = _table_scene(box_model, xy_mm=(40.0, -30.0))
    shape = resting_shape(box_model)
    assert len(shape.ups) == 6  # a box rests on any of its faces
    depth, tilt, scale = plane_misfit(plane, shape, pose.R[None], pose.t[None])
    assert depth[0] < 1e-9 and tilt[0] < 1e-6 and scale[0] == pytest.approx(1.0)
    depth, tilt, scale = plane_misfit(plane, shape, pose.R[None], 1.2 * pose.t[None])
    assert depth[0] == pytest.approx(np.log(1.2)) and scale[0] == pytest.approx(1 / 1.2)
    # Tilted about the table's own horizontal axis through the box: the up direction moves 15 deg.
    axis = np.cross(plane.normal, pose.t)
    turned = Pose.from_rotvec(np.radians(15.0) * axis / np.linalg.norm(axis), [0.0, 0.0, 0.0]) @ Pose(pose.R, np.zeros(3))
    _, tilt, _ = plane_misfit(plane, shape, turned.R[None], pose.t[None])
    assert tilt[0] == pytest.approx(15.0, abs=1e-6)


def test_table_plane_from_world_and_json_and_bad_ones():
    from finepose.coarse.plane import SupportPlane

    world = viewpoint_to_pose(Viewpoint(0.0, 30.0, 0.0, 800.0))
    plane = SupportPlane.from_world(world.R, world.t)
    # The camera sits 800 mm from the world origin at 30 deg elevation: 400 mm above the table.
    assert plane.offset_mm == pytest.approx(-400.0)
    again = SupportPlane.from_dict({"cam_R_w2c": world.R.reshape(-1).tolist(), "cam_t_w2c": world.t.tolist()})
    assert np.allclose(again.normal, plane.normal) and again.offset_mm == pytest.approx(plane.offset_mm)
    scaled = SupportPlane.from_dict({"normal": (3 * plane.normal).tolist(), "offset_mm": plane.offset_mm})
    assert np.linalg.norm(scaled.normal) == pytest.approx(1.0)
    back = SupportPlane.from_dict(plane.to_dict())
    assert np.allclose(back.normal, plane.normal) and back.offset_mm == plane.offset_mm
    with pytest.raises(FineposeError, match="t.json: a table plane needs"):
        SupportPlane.from_dict({"up": [0, 0, 1]}, "t.json")
    with pytest.raises(FineposeError, match="t.json: a table plane needs"):
        SupportPlane.from_dict([0, 0, 1, -300], "t.json")  # JSON that is no object
    with pytest.raises(FineposeError, match="t.json: not a table plane"):
        SupportPlane.from_dict(300, "t.json")
    with pytest.raises(FineposeError, match="t.json: the camera must be above"):
        SupportPlane.from_dict({"normal": [0, -1, 0], "offset_mm": 300.0}, "t.json")
    with pytest.raises(FineposeError, match="normal must be 3 finite numbers"):
        SupportPlane.from_dict({"normal": [0, 0], "offset_mm": -300.0})
    with pytest.raises(FineposeError, match="not a table plane"):
        SupportPlane.from_dict({"normal": [0, -1, 0]})


def test_rest_on_sets_a_tilted_floating_pose_down_on_the_table(box_model):
    """A resting box turned 8 deg off its resting pose about a horizontal axis and moved 10% farther
    along its ray is set back down exactly where it rested."""
    from finepose.coarse.plane import plane_misfit, resting_shape, rest_on
    from finepose.geometry import Pose

    plane, pose = _table_scene(box_model, xy_mm=(-60.0, 20.0), k=1, turn_deg=70.0)
    axis = np.cross(plane.normal, pose.t)
    tilt = Pose.from_rotvec(np.radians(8.0) * axis / np.linalg.norm(axis), [0.0, 0.0, 0.0])
    off = Pose(tilt.R @ pose.R, 1.1 * pose.t)
    shape = resting_shape(box_model)
    assert plane_misfit(plane, shape, off.R[None], off.t[None])[1][0] == pytest.approx(8.0, abs=1e-6)
    back = rest_on(plane, shape, off)
    assert np.allclose(back.R, pose.R, atol=1e-9) and np.allclose(back.t, pose.t, atol=1e-6)


def test_table_of_poses_finds_the_plane_two_objects_share(box_model):
    """Two boxes resting on one table, and one standing on another plane: the table two of them
    share is found; one object alone gives no table."""
    from finepose.coarse.plane import resting_shape, table_of_poses

    plane, a = _table_scene(box_model, xy_mm=(-80.0, 40.0), k=0, turn_deg=10.0)
    _, b = _table_scene(box_model, xy_mm=(90.0, -30.0), k=2, turn_deg=-50.0)
    _, c = _table_scene(box_model, distance_mm=600.0, elevation_deg=70.0, k=1)  # on another plane
    shape = resting_shape(box_model)
    found = table_of_poses([shape] * 3, [a, b, c])
    assert found.normal @ plane.normal > np.cos(np.radians(0.01)) and found.offset_mm == pytest.approx(plane.offset_mm)
    assert table_of_poses([shape], [a]) is None
