"""The learned view score (finepose.cnn.views): its training crops and targets against the coarse
stage's own crops and exemplar poses, training, the file, and how it steers the coarse hypotheses."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

import torch  # noqa: F401  (the cnn extra is part of the test setup: a missing torch fails, never skips)
import torch._dynamo  # noqa: F401  (the optimizers load triton, which crashes once Mesa is loaded: load it at collection)

from finepose import FineposeError
from finepose.cnn.views import (ViewCrops, ViewSampler, ViewTrainConfig, exemplar_rotations, load_view_scorer, model_symmetries,
                                pose_view_log_prob, train_view_net, view_input, view_training_crops, view_weights)
from finepose.coarse.identify import coarse_hypotheses, exemplar_pose, library_rolls
from finepose.coarse.library import square_crop
from finepose.data.bop import BopDataset
from finepose.data.synth import SynthConfig, generate
from finepose.geometry.viewpoint import ray_rotation


@pytest.fixture(scope="module")
def tiny_scenes(tmp_path_factory, lmo_models, renderer):
    out = tmp_path_factory.mktemp("views") / "ds"
    generate({k: lmo_models[k] for k in (1, 9)}, out, SynthConfig(scenes=2, images_per_scene=2, objects=(2, 3), distractors=(0, 1),
                                                                  split="train", seed=5), renderer)
    return out


def _rot_err_deg(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def test_view_input_masks_colour_and_centres_values():
    rgb = np.full((2, 8, 8, 3), 255, np.uint8)
    masks = np.zeros((2, 8, 8), np.uint8)
    masks[:, :4] = 255
    x = view_input(rgb, masks)
    assert x.shape == (2, 4, 8, 8) and x.dtype == np.float32
    assert np.allclose(x[:, :3, :4], 0.5) and np.allclose(x[:, :3, 4:], 0.0)  # colour only inside the mask
    assert np.allclose(x[:, 3, :4], 0.5) and np.allclose(x[:, 3, 4:], -0.5)


def test_training_crop_is_the_coarse_stage_crop(tiny_scenes, lmo_models, duck_ape_library):
    lib = duck_ape_library
    crops = view_training_crops(tiny_scenes, lib.object_ids)
    im = next(iter(BopDataset(tiny_scenes, "train").images()))
    image = im.read_rgb()
    g = next(g for g in im.gt if g.visib_fract >= 0.1)
    sampler = ViewSampler(lib, crops, model_symmetries(lmo_models), ViewTrainConfig())
    i = 0  # the first instance kept is the first image's first visible object
    assert crops.obj_ids[i] == g.obj_id
    box = tuple(float(v) for v in crops.boxes[i])
    n = lib.crop_px
    m8 = im.read_mask(g.gt_id).astype(np.uint8) * 255
    for roll in (0.0, 30.0):
        M = cv2.getRotationMatrix2D((n / 2.0, n / 2.0), roll, 1.0)
        want = cv2.warpAffine(square_crop(image, box, n), M, (n, n)).astype(float)
        want_m = cv2.warpAffine(square_crop(m8, box, n), M, (n, n)) > 127
        got, got_m = sampler.crop(i, roll, jitter=False)
        inside = want_m & (got_m > 127)
        assert (want_m != (got_m > 127)).mean() < 0.03
        assert np.abs(got - want)[inside].mean() < 8.0  # two interpolations instead of one


def test_proposal_masks_add_a_crop_for_each_object_a_proposal_covers(tiny_scenes, duck_ape_library):
    from finepose.propose.proposal import Proposal, mask_box

    lib = duck_ape_library
    plain = view_training_crops(tiny_scenes, lib.object_ids)
    images = list(BopDataset(tiny_scenes, "train").images())
    first = images[0]
    g = next(g for g in first.gt if g.visib_fract >= 0.1)
    vis = first.read_mask(g.gt_id)
    shrunk = cv2.erode(vis.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # IoU well over 0.5
    stray = np.zeros_like(vis)
    stray[:10, :10] = True

    def proposer(image, camera):
        assert image.shape[:2] == vis.shape and camera.K.shape == (3, 3)
        if np.array_equal(image, first.read_rgb()):
            return [Proposal(stray, mask_box(stray), 1.0), Proposal(shrunk, mask_box(shrunk), 0.5)]
        return [Proposal(stray, mask_box(stray), 1.0)]  # covers nothing: no crop

    got = view_training_crops(tiny_scenes, lib.object_ids, proposer=proposer)
    assert len(got) == len(plain) + 1
    # the first object's own crop, then the one the proposal's mask and box cut, same truth
    assert np.allclose(got.boxes[0], plain.boxes[0]) and np.allclose(got.boxes[1], mask_box(shrunk))
    assert got.obj_ids[1] == got.obj_ids[0] == g.obj_id and np.allclose(got.rotations[1], got.rotations[0])
    assert (got.masks[1] > 127).sum() < (got.masks[0] > 127).sum()
    assert np.array_equal(got.rgb[2:], plain.rgb[1:])


def test_target_is_spread_over_the_exemplars_that_show_the_object(duck_ape_library):
    lib = duck_ape_library
    R0 = exemplar_rotations(lib)
    e = int(np.nonzero((lib.obj_ids == 9) & (np.abs(lib.elevation_deg - 25) < 15))[0][0])
    roll = 20.0
    c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    crops = ViewCrops(np.zeros((1, 96, 96, 3), np.uint8), np.zeros((1, 96, 96), np.uint8), np.array([9]), (Rz @ R0[e])[None],
                      np.array([[10.0, 10.0, 40.0, 40.0]]))
    sampler = ViewSampler(lib, crops, {}, ViewTrainConfig())
    t = sampler.target(0, roll)
    assert t.shape == (len(lib) + 1,) and np.isclose(t.sum(), 1.0)
    assert int(np.argmax(t)) == e
    assert np.all(t[:-1][lib.obj_ids != 9] == 0)
    # every exemplar with weight is within the cut of the truth at that roll
    for k in np.nonzero(t[:-1])[0]:
        assert _rot_err_deg(Rz @ R0[k], Rz @ R0[e]) < ViewTrainConfig().cut_deg
    # turned half round no upright exemplar shows it: the "no exemplar at this roll" class
    assert sampler.target(0, roll + 180.0)[-1] == 1.0
    # the rolls the sampler draws around are those at which an exemplar fits
    assert np.min(np.abs((sampler.good_rolls[0] - roll + 180) % 360 - 180)) < 1e-6


def test_pose_view_log_prob_reads_the_network_at_a_pose(scene, duck_ape_library):
    _, cam, _, _ = scene
    lib = duck_ape_library
    rolls = library_rolls(lib)
    duck = np.nonzero(lib.obj_ids == 9)[0]
    k = int(duck[np.argmin(np.abs(lib.elevation_deg[duck] - 25))])
    j = 3
    sure = np.full((len(rolls), len(lib)), -30.0)  # the network sure of exemplar k at roll j
    sure[j, k] = 0.0
    pose = exemplar_pose(lib, k, rolls[j], cam, (300.0, 200.0, 80.0, 90.0))
    R_rel = ray_rotation(pose.t).T @ pose.R
    one = np.eye(3)[None]
    w = view_weights(exemplar_rotations(lib, duck), R_rel, one, rolls[j])
    assert np.isclose(w.sum(), 1.0) and int(np.argmax(w)) == int(np.nonzero(duck == k)[0][0])
    at = pose_view_log_prob(sure, rolls, lib, 9, R_rel, one)
    assert np.isclose(at, np.log(w.max()), atol=1e-4)  # the exemplar's weight in the target of that pose
    # turned half round about the view axis the pose is nowhere near what the network is sure of
    half = np.diag([-1.0, -1.0, 1.0]) @ R_rel
    assert pose_view_log_prob(sure, rolls, lib, 9, half, one) < -25
    # ... unless a symmetry of the object makes the two the same
    S = half.T @ R_rel
    assert np.isclose(pose_view_log_prob(sure, rolls, lib, 9, half, np.stack([np.eye(3), S])), at, atol=1e-4)
    # the other object's exemplars are not the duck's
    assert pose_view_log_prob(sure, rolls, lib, 1, R_rel, one) < -25


def test_view_network_trains_loads_and_refuses_foreign_files(tiny_scenes, lmo_models, duck_ape_library, renderer, tmp_path):
    from finepose.coarse import build_library

    lib = duck_ape_library
    crops = view_training_crops(tiny_scenes, lib.object_ids)
    out = tmp_path / "views.pt"
    cfg = ViewTrainConfig(iterations=40, batch_size=8, lr=0.002, wrong_roll_share=0.0, seed=1, threads=1)
    i = int(np.nonzero(crops.obj_ids == 9)[0][0])
    one = ViewCrops(*(getattr(crops, k)[i:i + 1] for k in ("rgb", "masks", "obj_ids", "rotations", "boxes")))
    summary, losses = train_view_net(lib, one, model_symmetries(lmo_models), out, cfg)
    assert losses == torch.load(out, weights_only=True)["losses"]
    assert summary["iterations"] == 40 and len(losses) == 40
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])  # it learns its one object
    scorer = load_view_scorer(out, lib)
    rgb, m = ViewSampler(lib, one, {}, cfg).crop(0, 0.0, jitter=False)
    logp = scorer(np.stack([rgb, rgb]), np.stack([m, m]))
    assert logp.shape == (2, len(lib)) and np.all(logp <= 0) and np.allclose(logp[0], logp[1], atol=1e-5)
    again = logp.copy()
    logp[:] = 0.0  # the caller's array is its own: the same crops scored again give the same
    assert np.array_equal(scorer(np.stack([rgb, rgb]), np.stack([m, m])), again)
    assert not np.array_equal(scorer(np.stack([rgb, 255 - rgb]), np.stack([m, m]))[1], again[1])
    assert load_view_scorer(out, lib) is scorer  # loaded once per process
    other = build_library({1: lmo_models[1]}, renderer, views="ico1")
    with pytest.raises(FineposeError, match="another library"):
        load_view_scorer(out, other)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a network")
    with pytest.raises(FineposeError, match="not a readable view network"):
        load_view_scorer(bad, lib)
    with pytest.raises(FineposeError, match="no such view network"):
        load_view_scorer(tmp_path / "missing.pt", lib)
    with pytest.raises(FineposeError, match="not in the library"):
        train_view_net(other, one, {}, tmp_path / "x.pt", cfg)
    assert not (tmp_path / "x.pt").exists()


def test_view_scores_steer_the_coarse_hypotheses(scene, duck_ape_library):
    image, cam, truths, masks = scene
    lib = duck_ape_library
    ys, xs = np.nonzero(masks[9])
    box = (float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1))
    rolls = library_rolls(lib)
    plain = coarse_hypotheses(lib, image, cam, box, obj_ids=[9], top_k=3, mask=masks[9])
    assert coarse_hypotheses(lib, image, cam, box, obj_ids=[9], top_k=3, mask=masks[9], view_scores=lambda r, m: 1 / 0,
                             view_weight=0.0)[0].exemplar == plain[0].exemplar
    # a view score sure of one (exemplar, roll) puts it first
    k = int(np.nonzero(lib.obj_ids == 9)[0][-1])
    j = len(rolls) - 1
    seen = []

    def sure(rgb, m):
        seen.append(rgb.shape)
        out = np.full((len(rgb), len(lib)), -20.0)
        out[j, k] = 0.0
        return out

    top = coarse_hypotheses(lib, image, cam, box, obj_ids=[9], top_k=3, mask=masks[9], view_scores=sure, view_weight=100.0)[0]
    assert (top.exemplar, top.roll_deg) == (k, rolls[j])
    assert seen == [(len(rolls), lib.crop_px, lib.crop_px, 3)]
    assert _rot_err_deg(top.pose.R, exemplar_pose(lib, k, rolls[j], cam, box).R) < 1e-6


def test_cli_train_views_and_estimate_with_it(tiny_scenes, duck_ape_library, lmo_root, tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "finepose.cli", *map(str, args)], capture_output=True, text=True)

    lib_path = duck_ape_library.save(tmp_path / "lib.npz")
    models = lmo_root / "models"
    out = tmp_path / "v.pt"
    r = run("train-views", tiny_scenes, "--library", lib_path, "--models", models, "--out", out, "--iterations", 3, "--batch-size", 4,
            "--threads", 1, "--proposal-masks")
    assert r.returncode == 0, r.stderr
    summary = json.loads(out.with_suffix(".train.json").read_text())
    assert summary["iterations"] == 3 and summary["proposal_masks"] is True
    # the proposals' crops join the annotated objects' own (synthetic scenes: they cover some)
    assert summary["instances"] > len(view_training_crops(tiny_scenes, duck_ape_library.object_ids))
    assert out.with_suffix(".loss.png").stat().st_size > 0
    im = next(iter(BopDataset(tiny_scenes, "train").images()))
    est = ("estimate", im.rgb_path(), "--library", lib_path, "--models", models, "--camera", tiny_scenes / "camera.json")
    r = run(*est, "--out", tmp_path / "est", "--view-net", out, "--workers", 1, "--max-refine", 1)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "est" / "results.csv").is_file()
    found = [o for f in (tmp_path / "est").glob("*/poses.json") for o in json.loads(f.read_text())["objects"]]
    assert all("view_log_prob" in o for o in found)  # the network's say on each pose
    bad = tmp_path / "bad.pt"
    bad.write_text("x")
    r = run(*est, "--out", tmp_path / "est2", "--view-net", bad)
    assert r.returncode != 0 and "not a readable view network" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "est2").exists()
    r = run("train-views", tiny_scenes, "--library", lib_path, "--models", models, "--out", tmp_path / "w.pt", "--iterations", 0)
    assert r.returncode != 0 and "--iterations" in r.stderr and not (tmp_path / "w.pt").exists()
