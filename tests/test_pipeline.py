import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import noise_background
from finepose import FineposeError
from finepose.data.poses import mask_to_rle, read_poses_json, rle_to_mask
from finepose.evaluate import metrics as M
from finepose.pipeline import find_objects, list_images
from finepose.propose import mask_box


@pytest.fixture(scope="module")
def found(scene, duck_ape_library, lmo_models, renderer):
    image, cam, truths, masks = scene
    return find_objects(image, cam, duck_ape_library, {k: lmo_models[k] for k in (1, 9)}, renderer=renderer)


def test_find_objects_on_a_rendered_scene(found, scene, lmo_models):
    image, cam, truths, masks = scene
    # One estimate each: a second fit of the duck far behind the first, all but hidden by it
    # (found by one of the 5 windows per object), is dropped (max_hidden_fraction).
    assert sorted(e.obj_id for e in found) == [1, 9]
    for e in found:
        truth = truths[e.obj_id]
        m = lmo_models[e.obj_id]
        assert M.symmetric_rotation_error_deg(e.pose.R, truth.R, m.symmetry_transforms()[0]) < 5.0
        assert M.translation_error_mm(e.pose.t, truth.t) < 0.05 * truth.t[2]
        assert 0.5 <= e.score <= 1.0 and e.coarse_pose is not None
        # The visible mask is the rendered one and the two objects do not overlap here.
        assert M.box_iou(e.box, mask_box(masks[e.obj_id])) > 0.8  # the visible box, near the true one
        inter = np.logical_and(e.extra["mask"], masks[e.obj_id]).sum()
        assert inter / np.logical_or(e.extra["mask"], masks[e.obj_id]).sum() > 0.8
        assert e.extra["hidden_fraction"] < 0.05 and e.extra["behind"] == [] and e.extra["in_front_of"] == []


def test_colour_evidence_weighs_in_the_choice_among_candidates(scene, duck_ape_library, lmo_models, renderer):
    """A proposal over the duck with both objects as candidates (and both among its coarse
    hypotheses): shape and appearance pick the duck; colour evidence for the ape strong enough
    outweighs them, as ``colour_weight`` says."""
    from finepose.pipeline import PipelineOptions, _estimate_proposal
    from finepose.propose import Proposal

    image, cam, truths, masks = scene
    models = {k: lmo_models[k] for k in (1, 9)}

    def chosen(colour: dict, weight: float) -> int:
        p = Proposal(masks[9], mask_box(masks[9]), 1.0, [(o, colour[o]) for o in (9, 1)])
        opt = PipelineOptions(refine=False, colour_weight=weight, top_k=20)  # both objects among the hypotheses
        (est,) = _estimate_proposal(p, 1, image, cam, duck_ape_library, models, opt, renderer)
        return est.obj_id

    assert chosen({9: 0.0, 1: 0.0}, 4.0) == 9  # no colour difference: shape decides
    assert chosen({9: -3.0, 1: 3.0}, 0.0) == 9  # colour not weighed
    assert chosen({9: -3.0, 1: 3.0}, 4.0) == 1  # 24 z-score points of colour for the ape
    assert chosen({9: 3.0, 1: -3.0}, 4.0) == 9


def test_appearance_weighs_in_the_choice_among_candidates(scene, duck_ape_library, lmo_models, renderer):
    """A proposal over the duck whose colour evidence leans to the ape by enough to outweigh the
    coarse scores: the duck rendered at its best hypothesis agrees with the image in shading and
    inner edges and the ape does not, which puts the duck first again."""
    from finepose.pipeline import PipelineOptions, rank_candidates
    from finepose.propose import Proposal

    image, cam, truths, masks = scene
    models = {k: lmo_models[k] for k in (1, 9)}
    p = Proposal(masks[9], mask_box(masks[9]), 1.0, [(9, -1.0), (1, 1.0)])
    plain = PipelineOptions(top_k=20, choice_gradient_weight=0.0, choice_shading_weight=0.0)
    assert rank_candidates(p, image, cam, duck_ape_library, models, plain, renderer)[0] == [1, 9]
    ranked, hyps = rank_candidates(p, image, cam, duck_ape_library, models, PipelineOptions(top_k=20), renderer)
    assert ranked == [9, 1] and {h.obj_id for h in hyps} == {1, 9}


def test_prescreen_keeps_the_hypothesis_whose_inner_edges_agree(scene, lmo_models, renderer):
    """Three hypotheses of the duck, two turned 25 deg out of the image plane and scored higher by
    the exemplars: the gradient agreement lifts the true pose to the top, the score alone does not."""
    from finepose.coarse.identify import Hypothesis
    from finepose.geometry import Pose
    from finepose.pipeline import prescreen_hypotheses
    from scipy.spatial.transform import Rotation

    image, cam, truths, masks = scene
    true = truths[9]
    turned = [Pose(Rotation.from_euler(ax, 25, degrees=True).as_matrix() @ true.R, true.t) for ax in ("x", "y")]
    hyps = [Hypothesis(9, 0, 0.0, 2.0, turned[0]), Hypothesis(9, 1, 0.0, 1.5, turned[1]), Hypothesis(9, 2, 0.0, 0.0, true)]
    box = mask_box(masks[9])
    model = lmo_models[9].proxy()
    (best,) = prescreen_hypotheses(hyps, image, cam, model, box, 1, gradient_weight=2.0, renderer=renderer)
    assert best is hyps[2]
    (best,) = prescreen_hypotheses(hyps, image, cam, model, box, 1, gradient_weight=0.0, renderer=renderer)
    assert best is hyps[0]
    assert prescreen_hypotheses(hyps, image, cam, model, box, 2, renderer=renderer)[0] is hyps[2]


def test_a_proposal_pool_gives_the_same_estimates(found, scene, duck_ape_library, lmo_models, renderer):
    """Two processes working on the image's proposals find exactly what one process finds."""
    from finepose.pipeline import ProposalPool

    image, cam, truths, masks = scene
    models = {k: lmo_models[k] for k in (1, 9)}
    with ProposalPool(duck_ape_library, models, processes=2) as pool:
        pooled = find_objects(image, cam, duck_ape_library, models, renderer=renderer, pool=pool)
    assert [e.obj_id for e in pooled] == [e.obj_id for e in found]
    for a, b in zip(pooled, found):
        np.testing.assert_array_equal(a.pose.R, b.pose.R)
        np.testing.assert_array_equal(a.pose.t, b.pose.t)
        assert a.score == b.score and (a.extra["mask"] == b.extra["mask"]).all()


def test_a_proposal_pool_refuses_one_process(duck_ape_library, lmo_models):
    from finepose.pipeline import ProposalPool

    with pytest.raises(FineposeError, match="at least 2 processes"):
        ProposalPool(duck_ape_library, {k: lmo_models[k] for k in (1, 9)}, processes=1)


def test_a_proposal_pool_of_other_models_is_refused(scene, duck_ape_library, lmo_models):
    from finepose.pipeline import ProposalPool

    image, cam, truths, masks = scene
    with ProposalPool(duck_ape_library, {k: lmo_models[k] for k in (1, 9)}, processes=2) as pool:
        with pytest.raises(FineposeError, match="another library or models"):
            find_objects(image, cam, duck_ape_library, {k: lmo_models[k] for k in (1, 9)}, pool=pool)


def test_an_image_without_the_objects_gives_nothing(duck_ape_library, lmo_models, camera):
    for seed in (0, 5):
        assert find_objects(noise_background(seed), camera, duck_ape_library, {k: lmo_models[k] for k in (1, 9)}) == []


def test_depth_order_of_overlapping_objects(lmo_models, renderer, camera):
    """The object in front keeps its whole silhouette; the one behind gets the rest, flagged."""
    from finepose.estimate import Estimate
    from finepose.geometry import Pose
    from finepose.pipeline import _depth_order

    front = Estimate(9, Pose(np.eye(3), np.array([0.0, 0.0, 500.0])), score=0.9)
    back = Estimate(1, Pose(np.eye(3), np.array([20.0, 0.0, 700.0])), score=0.8)
    ests = [back, front]
    _depth_order(ests, [renderer.render_mask(camera, lmo_models[e.obj_id], e.pose) > 0 for e in ests],
                 [lmo_models[e.obj_id] for e in ests], camera, renderer)
    assert front.extra["hidden_fraction"] == 0.0 and front.extra["behind"] == []
    assert back.extra["hidden_fraction"] > 0.2 and back.extra["behind"] == [1] and front.extra["in_front_of"] == [0]
    alone = renderer.render_mask(camera, lmo_models[1], back.pose) > 0
    assert back.extra["mask"].sum() < alone.sum() and not np.logical_and(back.extra["mask"], front.extra["mask"]).any()
    # Hidden by a better-scoring estimate: the share counted against it; by a weaker one: not.
    assert back.extra["hidden_by_better_fraction"] == pytest.approx(back.extra["hidden_fraction"])
    front.score = 0.7
    _depth_order(ests, [renderer.render_mask(camera, lmo_models[e.obj_id], e.pose) > 0 for e in ests],
                 [lmo_models[e.obj_id] for e in ests], camera, renderer)
    assert back.extra["hidden_fraction"] > 0.2 and back.extra["hidden_by_better_fraction"] == 0.0


def test_rle_round_trip():
    rng = np.random.default_rng(0)
    m = rng.uniform(size=(48, 64)) > 0.7
    rle = mask_to_rle(m)
    assert rle["size"] == [48, 64] and isinstance(rle["counts"], str)
    np.testing.assert_array_equal(rle_to_mask(json.loads(json.dumps(rle))), m)


def test_list_images(tmp_path):
    (tmp_path / "a.png").write_bytes(b"x")
    (tmp_path / "b.txt").write_text("no")
    assert list_images([tmp_path]) == [tmp_path / "a.png"]
    with pytest.raises(FineposeError, match="no such image"):
        list_images([tmp_path / "none.png"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FineposeError, match="no images"):
        list_images([tmp_path / "empty"])


def test_estimate_command(tmp_path, scene, duck_ape_library, lmo_root):
    from finepose.data.io import write_image

    image, cam, truths, masks = scene
    imgs = tmp_path / "images"
    imgs.mkdir()
    write_image(imgs / "scene.png", image)
    write_image(imgs / "empty.png", noise_background(3))
    (tmp_path / "camera.json").write_text(json.dumps(cam.to_dict()))
    lib = duck_ape_library.save(tmp_path / "lib.npz")
    cmd = [sys.executable, "-m", "finepose.cli", "estimate", str(imgs), "--library", str(lib), "--camera",
           str(tmp_path / "camera.json"), "--models", str(lmo_root / "models"), "--out", str(tmp_path / "out"), "--workers", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    poses = read_poses_json(tmp_path / "out" / "scene" / "poses.json")
    assert sorted(o for o, _, _ in poses) == [1, 9]
    assert read_poses_json(tmp_path / "out" / "empty" / "poses.json") == []
    assert (tmp_path / "out" / "scene" / "overlay.png").is_file()
    rows = (tmp_path / "out" / "results.csv").read_text().strip().splitlines()
    assert rows[0].startswith("scene_id,im_id,obj_id") and len(rows) == 3
    rec = json.loads((tmp_path / "out" / "scene" / "poses.json").read_text())
    assert rle_to_mask(rec["objects"][0]["mask"]).shape == (480, 640)
    # Bad input: an image of another size than the camera's, a missing library.
    write_image(imgs / "small.png", image[:240, :320])
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 2 and "small.png" in r.stderr and "640x480" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(cmd[:6] + [str(tmp_path / "none.npz")] + cmd[7:], capture_output=True, text=True)
    assert r.returncode == 2 and "no such library" in r.stderr


def test_estimate_bad_input(tmp_path, scene, duck_ape_library, lmo_root):
    """Grey images are converted; a camera JSON without intrinsics and an unreadable image are one-line errors."""
    import cv2

    image, cam, truths, masks = scene
    lib = duck_ape_library.save(tmp_path / "lib.npz")
    cv2.imwrite(str(tmp_path / "grey.png"), cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    (tmp_path / "camera.json").write_text(json.dumps(cam.to_dict()))
    base = [sys.executable, "-m", "finepose.cli", "estimate", "--library", str(lib), "--models", str(lmo_root / "models"),
            "--out", str(tmp_path / "out")]
    r = subprocess.run(base + [str(tmp_path / "grey.png"), "--camera", str(tmp_path / "camera.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (tmp_path / "nocam.json").write_text(json.dumps({"width": 640, "height": 480}))
    r = subprocess.run(base + [str(tmp_path / "grey.png"), "--camera", str(tmp_path / "nocam.json")], capture_output=True, text=True)
    assert r.returncode == 2 and "nocam.json" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "bad.png").write_bytes(b"not an image")
    r = subprocess.run(base + [str(tmp_path / "bad.png"), "--camera", str(tmp_path / "camera.json")], capture_output=True, text=True)
    assert r.returncode == 2 and "bad.png" in r.stderr and "Traceback" not in r.stderr
    # A table plane: given as JSON it is read (and used); a plane below which the camera sits is an error.
    (tmp_path / "table.json").write_text(json.dumps({"normal": [0.0, -0.8, -0.6], "offset_mm": -400.0}))
    with_table = base + [str(tmp_path / "grey.png"), "--camera", str(tmp_path / "camera.json"), "--workers", "1", "--table"]
    r = subprocess.run(with_table + [str(tmp_path / "table.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (tmp_path / "under.json").write_text(json.dumps({"normal": [0.0, -0.8, -0.6], "offset_mm": 400.0}))
    r = subprocess.run(with_table + [str(tmp_path / "under.json")], capture_output=True, text=True)
    assert r.returncode == 2 and "under.json: the camera must be above" in r.stderr and "Traceback" not in r.stderr


def test_find_objects_on_given_mask_proposals(scene, duck_ape_library, lmo_models, renderer):
    """Proposals as the CNN gives them (one object, a visible mask) drive the pipeline, the mask
    seeding the refinement's segmentation or (``proposal_masks``) holding it."""
    from finepose.pipeline import PipelineOptions
    from finepose.propose import Proposal

    image, cam, truths, masks = scene
    props = [Proposal(masks[o], mask_box(masks[o]), 0.9, [(o, 0.9)], source="cnn") for o in (9, 1)]
    for opts in (PipelineOptions(), PipelineOptions(proposal_masks=("cnn",))):
        found = find_objects(image, cam, duck_ape_library, {k: lmo_models[k] for k in (1, 9)}, opts, proposals=props, renderer=renderer)
        assert sorted(e.obj_id for e in found) == [1, 9]
        for e in found:
            sym = lmo_models[e.obj_id].symmetry_transforms()[0]
            assert M.symmetric_rotation_error_deg(e.pose.R, truths[e.obj_id].R, sym) < 5.0


def test_given_proposals_joined_by_the_classical_ones(scene, duck_ape_library, lmo_models, renderer):
    """With ``classical_too`` the classical proposals join given ones (as the CNN's) in one plan:
    an object the given proposals miss is found from the classical ones, one they hold is not
    found twice."""
    from finepose.pipeline import PipelineOptions
    from finepose.propose import Proposal

    image, cam, truths, masks = scene
    models = {k: lmo_models[k] for k in (1, 9)}
    props = [Proposal(masks[9], mask_box(masks[9]), 0.9, [(9, 0.9)], source="cnn")]
    alone = find_objects(image, cam, duck_ape_library, models, proposals=props, renderer=renderer)
    both = find_objects(image, cam, duck_ape_library, models, PipelineOptions(classical_too=True), proposals=props, renderer=renderer)
    assert [e.obj_id for e in alone] == [9]
    assert sorted(e.obj_id for e in both) == [1, 9]
    for e in both:
        sym = lmo_models[e.obj_id].symmetry_transforms()[0]
        assert M.symmetric_rotation_error_deg(e.pose.R, truths[e.obj_id].R, sym) < 5.0


def test_a_known_table_tells_a_box_from_its_double(box_model, renderer):
    """Two boxes of one shape, one twice the other's size, resting on a table: each region shows a
    box that either could be (the big one twice as far away). With the table known only the right
    one rests on it at the depth its region's box implies, and each is found as itself (without
    it, measured: the big one taken for the small one at 40% of its depth)."""
    import trimesh
    from conftest import model_from_trimesh
    from test_coarse import _table_scene

    from finepose.coarse import build_library
    from finepose.geometry import Camera
    from finepose.pipeline import PipelineOptions
    from finepose.propose import Proposal

    big_mesh = trimesh.creation.box(extents=(200.0, 120.0, 80.0))
    big_mesh.unmerge_vertices()
    small, big = box_model, model_from_trimesh(big_mesh, obj_id=2, name="big box")
    models = {1: small, 2: big}
    lib = build_library(models, renderer, views="ico2")
    cam = Camera.from_intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    table, small_pose = _table_scene(small, distance_mm=700.0, xy_mm=(-150.0, 60.0), k=0, turn_deg=25.0)
    _, big_pose = _table_scene(big, distance_mm=700.0, xy_mm=(160.0, -40.0), k=0, turn_deg=-35.0)
    truths = {1: small_pose, 2: big_pose}
    res = renderer.render(cam, [(small, small_pose), (big, big_pose)], rgb=True, ambient=0.45)
    image = np.where((res.mask > 0)[..., None], res.rgb, noise_background(3))
    props = [Proposal(res.mask == i + 1, mask_box(res.mask == i + 1), 0.9, [(1, 0.9), (2, 0.9)], source="cnn") for i in range(2)]
    found = find_objects(image, cam, lib, models, PipelineOptions(), proposals=props, renderer=renderer, table=table)
    assert sorted(e.obj_id for e in found) == [1, 2]
    for e in found:
        assert np.linalg.norm(e.pose.t - truths[e.obj_id].t) < 0.03 * truths[e.obj_id].t[2]
        assert e.extra["table_tilt_deg"] < 3.0 and e.extra["table_depth_misfit"] < 0.03
    from finepose.pipeline import ProposalPool

    with ProposalPool(lib, models, 2) as pool:  # the table and the resting shapes reach its processes
        pooled = find_objects(image, cam, lib, models, PipelineOptions(), proposals=props, renderer=renderer, table=table, pool=pool)
    assert [(e.obj_id, e.pose.t.tolist()) for e in pooled] == [(e.obj_id, e.pose.t.tolist()) for e in found]


class _SureViewNet:
    """A stand-in view network sure of one (roll, exemplar) of the library."""

    kernel = (8.0, 20.0)

    def __init__(self, n_rolls: int, n_exemplars: int, roll: int, exemplar: int):
        self.out = np.full((n_rolls, n_exemplars), -30.0)
        self.out[roll, exemplar] = 0.0

    def __call__(self, rgb, masks):
        assert len(rgb) == len(self.out)
        return self.out


def test_view_check_lowers_the_score_of_a_pose_the_network_finds_unlikely(scene, duck_ape_library, lmo_models):
    from finepose.cnn.views import exemplar_rotations, view_weights
    from finepose.coarse.identify import library_rolls
    from finepose.estimate import Estimate
    from finepose.geometry import Pose
    from finepose.geometry.viewpoint import ray_rotation
    from finepose.pipeline import PipelineOptions, _pose_view, _view_check
    from finepose.propose import Proposal

    image, cam, truths, masks = scene
    lib = duck_ape_library
    rolls = library_rolls(lib)
    duck = np.nonzero(lib.obj_ids == 9)[0]
    R_rel = ray_rotation(truths[9].t).T @ truths[9].R
    # the (roll, exemplar) that shows the true pose best
    w = np.stack([view_weights(exemplar_rotations(lib, duck), R_rel, np.eye(3)[None], r) for r in rolls])
    j, k = np.unravel_index(np.argmax(w), w.shape)
    net = _SureViewNet(len(rolls), len(lib), int(j), int(duck[k]))
    p = Proposal(masks[9], mask_box(masks[9]), 1.0, [(9, 1.0)])
    opt = PipelineOptions(view_score_weight=0.5, view_score_floor=-3.0)
    right = Estimate(9, truths[9], score=0.8)
    view = _pose_view(p, 9, image, lib, lmo_models, net)
    _view_check(right, view, opt)
    assert right.extra["view_log_prob"] > -3.0 and right.score == 0.8  # a likely pose keeps its score
    flipped = Estimate(9, Pose(truths[9].R @ np.diag([-1.0, -1.0, 1.0]), truths[9].t), score=0.8)
    _view_check(flipped, view, opt)
    q = flipped.extra["view_log_prob"]
    assert q < -20 and np.isclose(flipped.score, 0.8 * np.exp(-0.5 * (-3.0 - q)))
