"""CNN region proposals: networks, datasets, checkpoints, training, CRF, scores and the CLI."""

import json

import numpy as np
import pytest

import torch  # noqa: E402  (the cnn extra is part of the test setup: a missing torch fails, never skips)

from finepose import FineposeError  # noqa: E402
from finepose.cnn.checkpoint import Checkpoint, NetSpec, load_checkpoint, load_net, save_checkpoint  # noqa: E402
from finepose.cnn.crf import CrfParams, dense_crf  # noqa: E402
from finepose.cnn.datasets import BopSegDataset, Sample, VocSegDataset, augment, masks_boxes, open_dataset  # noqa: E402
from finepose.cnn.evaluate import class_map, confusion, evaluate_outputs, iou_per_class  # noqa: E402
from finepose.cnn.infer import RawOutput, Segmenter  # noqa: E402
from finepose.cnn.nets import PixelSoftmaxPredictor, SegNet, box_masks, semantic_labels  # noqa: E402
from finepose.cnn.train import TrainConfig, train_seg  # noqa: E402
from finepose.data.synth import SynthConfig, generate  # noqa: E402

SMALL = dict(min_side_px=120, max_side_px=160)


@pytest.fixture(scope="module")
def tiny_bop(tmp_path_factory, lmo_models, renderer):
    out = tmp_path_factory.mktemp("cnn") / "ds"
    models = {k: lmo_models[k] for k in (1, 5, 9)}
    generate(models, out, SynthConfig(scenes=2, images_per_scene=2, objects=(2, 3), distractors=(0, 1), width=160, height=120,
                                      split="train", seed=3), renderer)
    return out


def _images_targets(n=2, h=96, w=128):
    imgs = [torch.rand(3, h, w) for _ in range(n)]
    masks = torch.zeros(2, h, w, dtype=torch.uint8)
    masks[0, 10:40, 20:60] = 1
    masks[1, 50:90, 70:120] = 1
    tg = [{"boxes": torch.tensor([[20.0, 10, 60, 40], [70, 50, 120, 90]]), "labels": torch.tensor([1, 2]), "masks": masks}
          for _ in range(n)]
    return imgs, tg


@pytest.mark.parametrize("variant,backbone", [("deconv", "resnet18"), ("vkn-hole", "mobilenet_v3"), ("vkn-hole-skip", "resnet18"),
                                              ("deconv", "vgg16")])
def test_every_variant_trains_and_predicts_image_sized_masks(variant, backbone):
    torch.manual_seed(0)
    net = SegNet(variant, backbone, 3, min_side_px=96, max_side_px=128)
    imgs, tg = _images_targets()
    losses = net(imgs, tg)
    expect = {"loss_objectness", "loss_rpn_box_reg", "loss_classifier", "loss_box_reg"}
    expect.add("loss_mask" if variant == "deconv" else "loss_semantic")
    assert set(losses) == expect
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in net.last_layers())
    net.eval()
    with torch.no_grad():
        out = net([imgs[0]])[0]
    assert out["masks"].shape[1:] == (1, 96, 128)
    assert len(out["boxes"]) == len(out["labels"]) == len(out["scores"])


def test_mask_branch_trains_on_at_most_the_capped_positive_rois():
    imgs, tg = _images_targets()
    seen = []
    losses = {}
    for cap in (None, 3, 1000):
        torch.manual_seed(0)
        net = SegNet("deconv", "resnet18", 3, min_side_px=96, max_side_px=128)
        net.roi_heads.mask_rois_per_image = cap
        net.roi_heads.mask_head.register_forward_hook(lambda m, i, o: seen.append(len(i[0])))
        torch.manual_seed(1)
        losses[cap] = net(imgs, tg)
        assert torch.isfinite(losses[cap]["loss_mask"])
    # All positives: the two ground-truth boxes join the proposals, so there are more than 3 per image.
    assert seen[0] > 2 * 3 and seen[1] == 2 * 3 and seen[2] == seen[0]
    assert {k: float(v.detach()) for k, v in losses[1000].items()} == {k: float(v.detach()) for k, v in losses[None].items()}
    with pytest.raises(FineposeError, match="--mask-rois-per-image"):
        TrainConfig(mask_rois_per_image=0)


def test_unknown_variant_or_backbone_is_refused():
    with pytest.raises(FineposeError, match="--variant"):
        SegNet("fcn", "resnet18", 2)
    with pytest.raises(FineposeError, match="--backbone"):
        SegNet("deconv", "alexnet", 2)


def test_pixel_softmax_predictor_is_the_two_way_softmax():
    torch.manual_seed(1)
    p = PixelSoftmaxPredictor(4, 3)
    x = torch.randn(2, 4, 5, 5)
    s = p.scores(x).reshape(2, 3, 2, 5, 5)
    assert torch.allclose(torch.sigmoid(p(x)), s.softmax(2)[:, :, 1], atol=1e-6)


def test_semantic_labels_and_box_masks():
    _, tg = _images_targets(1, 40, 50)
    tg[0]["masks"] = tg[0]["masks"][:, :40, :50]
    lab = semantic_labels(tg, (48, 64))
    assert lab.shape == (1, 48, 64)
    assert (lab[0, 40:, :] == 255).all() and (lab[0, :, 50:] == 255).all()  # padding ignored
    assert lab[0, 20, 30] == 1 and lab[0, 0, 0] == 0
    probs = torch.zeros(3, 20, 20)
    probs[2] = 0.7
    m = box_masks(probs, torch.tensor([[2.0, 3.0, 10.0, 8.0]]), torch.tensor([2]))
    assert m.shape == (1, 20, 20)
    assert float(m[0, 3:8, 2:10].min()) == pytest.approx(0.7) and float(m.sum()) == pytest.approx(0.7 * 40)


def test_masks_boxes_are_exclusive_pixel_boxes():
    m = np.zeros((2, 10, 12), bool)
    m[0, 2:5, 3:9] = True
    assert masks_boxes(m).tolist() == [[3, 2, 9, 5], [0, 0, 0, 0]]


def test_augment_keeps_masks_and_boxes_consistent():
    rng = np.random.default_rng(0)
    img = np.full((60, 80, 3), 100, np.uint8)
    m = np.zeros((1, 60, 80), bool)
    m[20:40, 30:50] = True
    s = augment(Sample(img, np.array([1]), masks_boxes(m), m, "x"), rng, hflip=True)
    assert s.image.shape == img.shape and s.masks.shape[1:] == (60, 80)
    assert np.allclose(s.boxes, masks_boxes(s.masks))


def test_bop_dataset_reads_instances_and_refuses_missing_masks(tiny_bop, tmp_path):
    ds = BopSegDataset(tiny_bop, "train")
    assert ds.obj_ids == [1, 5, 9] and ds.has_masks
    s = ds[0]
    assert s.image.shape == (120, 160, 3) and s.masks.shape[0] == len(s.labels) == len(s.boxes)
    assert set(s.labels.tolist()) <= {1, 2, 3}
    assert np.allclose(s.boxes, masks_boxes(s.masks))
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(tiny_bop, bare)
    for d in bare.glob("train/*/mask_visib"):
        shutil.rmtree(d)
    with pytest.raises(FineposeError, match="no mask_visib"):
        BopSegDataset(bare, "train", require_masks=True)
    assert BopSegDataset(bare, "train").has_masks is False


def _write_voc(root, names=("a", "b")):
    from PIL import Image

    for sub in ("JPEGImages", "SegmentationClass", "SegmentationObject", "ImageSets/Segmentation"):
        (root / sub).mkdir(parents=True)
    for k, n in enumerate(names):
        rgb = np.full((30, 40, 3), 50 + 40 * k, np.uint8)
        Image.fromarray(rgb).save(root / "JPEGImages" / f"{n}.jpg")
        cls = np.zeros((30, 40), np.uint8)
        inst = np.zeros((30, 40), np.uint8)
        cls[5:15, 5:20] = 15  # person
        inst[5:15, 5:20] = 1
        cls[18:28, 22:38] = 12  # dog
        inst[18:28, 22:38] = 2
        cls[0, :] = inst[0, :] = 255  # void border
        for arr, sub in ((cls, "SegmentationClass"), (inst, "SegmentationObject")):
            im = Image.fromarray(arr, mode="P")
            im.putpalette(list(np.random.default_rng(0).integers(0, 255, 768)))
            im.save(root / sub / f"{n}.png")
    (root / "ImageSets/Segmentation/train.txt").write_text("\n".join(names) + "\n")


def test_voc_layout_gives_instances_with_voc_classes(tmp_path):
    _write_voc(tmp_path / "voc")
    ds = open_dataset(tmp_path / "voc", "train")
    assert isinstance(ds, VocSegDataset) and len(ds) == 2 and len(ds.class_names) == 20
    s = ds[1]
    assert s.labels.tolist() == [15, 12]
    assert s.boxes.tolist() == [[5, 5, 20, 15], [22, 18, 38, 28]]
    with pytest.raises(FineposeError, match="val.txt"):
        VocSegDataset(tmp_path / "voc", "val")


def test_sbd_layout(tmp_path):
    from PIL import Image
    from scipy.io import savemat

    root = tmp_path / "sbd"
    for sub in ("img", "cls", "inst"):
        (root / sub).mkdir(parents=True)
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(root / "img" / "x.jpg")
    seg = np.zeros((20, 30), np.uint8)
    seg[2:10, 3:12] = 7
    inst = (seg > 0).astype(np.uint8)
    savemat(root / "cls" / "x.mat", {"GTcls": {"Segmentation": seg}})
    savemat(root / "inst" / "x.mat", {"GTinst": {"Segmentation": inst}})
    (root / "train.txt").write_text("x\n")
    s = open_dataset(root, "train")[0]
    assert s.labels.tolist() == [7] and s.boxes.tolist() == [[3, 2, 12, 10]]


def _spec():
    return NetSpec("deconv", "resnet18", ["obj_000001", "obj_000005"], [1, 5], 96, 128)


def test_checkpoint_roundtrip_fp16_and_bad_files(tmp_path):
    spec = _spec()
    torch.manual_seed(0)
    net = spec.build()
    p = tmp_path / "w.pt"
    save_checkpoint(p, Checkpoint(spec, net.state_dict(), 7, [{"loss": 1.0}]), half=True)
    ck = load_checkpoint(p)
    assert ck.iteration == 7 and ck.spec == spec and ck.optimizer is None
    net2, spec2 = load_net(p)
    a = dict(net.state_dict())["roi_heads.box_predictor.cls_score.weight"]
    b = dict(net2.state_dict())["roi_heads.box_predictor.cls_score.weight"]
    assert torch.allclose(a, b, atol=1e-3)
    with pytest.raises(FineposeError, match="variant 'deconv', not 'vkn-hole'"):
        load_net(p, variant="vkn-hole")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(FineposeError, match="corrupt or truncated"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(FineposeError, match="not a finepose segmentation checkpoint"):
        load_checkpoint(other)
    with pytest.raises(FineposeError, match="no such weights file"):
        load_checkpoint(tmp_path / "missing.pt")
    wrong = tmp_path / "wrong.pt"
    save_checkpoint(wrong, Checkpoint(NetSpec("deconv", "resnet18", ["a", "b", "c"], None, 96, 128), net.state_dict()))
    with pytest.raises(FineposeError, match="do not fit"):
        load_net(wrong)


@pytest.mark.parametrize("optimizer", ["sgd", "adamw"])
def test_resumed_training_equals_uninterrupted(tiny_bop, tmp_path, optimizer):
    ds = BopSegDataset(tiny_bop, "train")
    cfg = dict(variant="vkn-hole", backbone="resnet18", lr=0.005 if optimizer == "sgd" else 0.0005, optimizer=optimizer,
               threads=1, checkpoint_every=1, **SMALL)
    full = train_seg(ds, tmp_path / "full.pt", TrainConfig(iterations=4, **cfg))
    assert full.complete and full.iteration == 4 and len(full.losses) == 4
    part = train_seg(ds, tmp_path / "part.pt", TrainConfig(iterations=2, **cfg))
    assert part.iteration == 2
    resumed = train_seg(ds, tmp_path / "part.pt", TrainConfig(iterations=4, **cfg))
    assert resumed.iteration == 4 and [r["loss"] for r in resumed.losses[:2]] == [r["loss"] for r in part.losses]
    for k, v in full.state_dict.items():
        if v.is_floating_point():
            assert torch.allclose(v, resumed.state_dict[k], atol=1e-4), k
    with pytest.raises(FineposeError, match="--restart"):
        train_seg(ds, tmp_path / "part.pt", TrainConfig(iterations=5, **{**cfg, "variant": "deconv"}))
    other = "adamw" if optimizer == "sgd" else "sgd"
    with pytest.raises(FineposeError, match=f"trained with --optimizer {optimizer}"):
        train_seg(ds, tmp_path / "part.pt", TrainConfig(iterations=5, **{**cfg, "optimizer": other}))
    with pytest.raises(FineposeError, match="--optimizer must be one of"):
        TrainConfig(optimizer="adam")


def test_fine_tuning_starts_from_the_given_network(tiny_bop, tmp_path):
    ds = BopSegDataset(tiny_bop, "train")
    cfg = dict(variant="vkn-hole", backbone="resnet18", optimizer="adamw", threads=1, checkpoint_every=10, **SMALL)
    base = train_seg(ds, tmp_path / "base.pt", TrainConfig(iterations=3, lr=0.0005, **cfg))
    fresh = train_seg(ds, tmp_path / "fresh.pt", TrainConfig(iterations=1, lr=1e-12, weight_decay=0.0, **cfg))
    tuned = train_seg(ds, tmp_path / "tuned.pt", TrainConfig(iterations=1, lr=1e-12, weight_decay=0.0,
                                                             from_weights=str(tmp_path / "base.pt"), **cfg))
    assert tuned.iteration == 1 and tuned.train_config["from_weights"] == str(tmp_path / "base.pt")
    floats = [k for k, v in base.state_dict.items() if v.is_floating_point() and "running" not in k and "num_batches" not in k]
    # With a vanishing lr one step leaves the weights where they started: the given network's.
    assert all(torch.allclose(tuned.state_dict[k], base.state_dict[k], atol=1e-6) for k in floats)
    assert not all(torch.allclose(fresh.state_dict[k], base.state_dict[k], atol=1e-6) for k in floats)
    with pytest.raises(FineposeError, match="not a deconv/resnet18 one"):
        train_seg(ds, tmp_path / "x.pt", TrainConfig(iterations=1, from_weights=str(tmp_path / "base.pt"), **{**cfg, "variant": "deconv"}))
    with pytest.raises(FineposeError, match="exclude each other"):
        train_seg(ds, tmp_path / "y.pt", TrainConfig(iterations=1, from_weights=str(tmp_path / "base.pt"), **cfg),
                  init_weights=tmp_path / "base.pt")
    with pytest.raises(FineposeError, match="no such weights file"):
        train_seg(ds, tmp_path / "z.pt", TrainConfig(iterations=1, from_weights=str(tmp_path / "missing.pt"), **cfg))


def test_training_fits_one_image(tiny_bop, tmp_path):
    """A few dozen steps on a single image drive the loss down and find its objects' pixels."""
    ds = BopSegDataset(tiny_bop, "train", scene_ids=[1])
    ds.images = ds.images[:1]
    ck = train_seg(ds, tmp_path / "fit.pt", TrainConfig(variant="vkn-hole", backbone="resnet18", iterations=40, lr=0.01,
                                                         warmup=10, threads=1, checkpoint_every=100, **SMALL))
    first = np.mean([r["loss_semantic"] for r in ck.losses[:5]])
    last = np.mean([r["loss_semantic"] for r in ck.losses[-5:]])
    assert last < 0.5 * first
    seg = Segmenter(tmp_path / "fit.pt", score_threshold=0.0)
    s = ds[0]
    raw = seg.raw(s.image)
    pred = raw.semantic.argmax(0) > 0
    truth = s.masks.any(0)
    assert (pred & truth).sum() / (pred | truth).sum() > 0.5


def test_dense_crf_snaps_noisy_labels_to_colour_regions():
    rng = np.random.default_rng(0)
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, 30:] = (200, 40, 40)
    truth = np.zeros((40, 60), int)
    truth[:, 30:] = 1
    p1 = np.clip(np.where(truth == 1, 0.6, 0.4) + rng.normal(0, 0.25, truth.shape), 0.01, 0.99)
    probs = np.stack([1 - p1, p1])
    before = (probs.argmax(0) == truth).mean()
    q = dense_crf(img, probs, CrfParams())
    after = (q.argmax(0) == truth).mean()
    assert before < 0.85 and after > 0.97
    with pytest.raises(FineposeError, match="do not match"):
        dense_crf(img, probs[:, :10], CrfParams())


def test_confusion_and_iou_analytic():
    gt = np.array([[0, 0, 1, 1]])
    pred = np.array([[0, 1, 1, 1]])
    c = confusion(gt, pred, 3)
    assert c.tolist() == [[1, 1, 0], [0, 2, 0], [0, 0, 0]]
    iou = iou_per_class(c)
    assert iou[0] == pytest.approx(0.5) and iou[1] == pytest.approx(2 / 3) and np.isnan(iou[2])
    m = np.zeros((2, 2, 4), bool)
    m[0, 0, :2] = m[1, 0, 1:] = True
    assert class_map((2, 4), [1, 2], m, order=[0.9, 0.1]).tolist() == [[1, 1, 2, 2], [0, 0, 0, 0]]


def test_perfect_outputs_score_one(tiny_bop):
    ds = BopSegDataset(tiny_bop, "train")
    seg = Segmenter.__new__(Segmenter)
    seg.spec, seg.score_threshold, seg.crf = NetSpec("deconv", "resnet18", ds.class_names, ds.obj_ids), 0.5, None
    outs = []
    for i in range(len(ds)):
        s = ds[i]
        outs.append((i, RawOutput(s.boxes, s.labels, np.full(len(s.labels), 0.9), s.masks.astype(np.float32), None, 0.0)))
    sc = evaluate_outputs(ds, seg, outs, None, "none")
    assert sc.mean_iou == pytest.approx(1.0) and sc.mask_ap["AP50"] == pytest.approx(1.0) and sc.box_ap["AP"] == pytest.approx(1.0)
    # Every detection moved off its object: nothing found.
    shifted = [(i, RawOutput(r.boxes + 200, r.labels, r.scores, np.roll(r.probs, 60, axis=2), None, 0.0)) for i, r in outs]
    sc = evaluate_outputs(ds, seg, shifted, None, "none")
    assert sc.box_ap["AP50"] == 0.0 and sc.mean_iou < 0.8


def test_cli_train_segment_eval_and_errors(tiny_bop, tmp_path):
    from typer.testing import CliRunner

    from finepose.cli import app

    r = CliRunner()
    w = tmp_path / "w.pt"
    res = r.invoke(app, ["train-seg", str(tiny_bop), "--out", str(w), "--iterations", "2", "--min-side-px", "120",
                         "--max-side-px", "160", "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert w.is_file() and w.with_suffix(".loss.png").is_file()
    summary = json.loads(w.with_suffix(".train.json").read_text())
    assert summary["iterations"] == 2 and summary["complete"]
    img = next((tiny_bop / "train" / "000001" / "rgb").glob("*.png"))
    res = r.invoke(app, ["segment", str(img), "--weights", str(w), "--out", str(tmp_path / "seg"), "--crf", "--score-threshold", "0"])
    assert res.exit_code == 0, res.output
    inst = json.loads((tmp_path / "seg" / img.stem / "instances.json").read_text())
    assert (tmp_path / "seg" / img.stem / "overlay.png").is_file() and inst["crf"]["smooth_weight"] == 3.0
    res = r.invoke(app, ["eval-seg", str(tiny_bop), "--split", "train", "--weights", str(w), "--out", str(tmp_path / "e.json"), "--crf"])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "e.json").read_text())["results"]
    assert [x["setting"] for x in rows] == ["none", "crf"] and 0.0 <= rows[0]["mean_iou"] <= 1.0
    assert (tmp_path / "e.md").read_text().startswith("| network")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = r.invoke(app, ["segment", str(img), "--weights", str(bad), "--out", str(tmp_path / "s2")])
    assert res.exit_code != 0 and "corrupt or truncated" in str(res.exception)
    assert not (tmp_path / "s2").exists()


def test_estimate_with_cnn_proposals(tiny_bop, tmp_path, scene, duck_ape_library, lmo_root):
    """The CLI's full pipeline runs on the CNN's proposals; weights for other objects are refused."""
    from typer.testing import CliRunner

    from finepose.cli import app
    from finepose.data.io import write_image, write_json

    ds = BopSegDataset(tiny_bop, "train")
    w = tmp_path / "w.pt"
    train_seg(ds, w, TrainConfig(iterations=2, threads=1, **SMALL))
    image, cam, _, _ = scene
    write_image(tmp_path / "scene.png", image)
    write_json(tmp_path / "camera.json", cam.to_dict())
    lib = tmp_path / "lib.npz"
    duck_ape_library.save(lib)
    res = CliRunner().invoke(app, ["estimate", str(tmp_path / "scene.png"), "--library", str(lib), "--camera", str(tmp_path / "camera.json"),
                                   "--out", str(tmp_path / "out"), "--models", str(lmo_root / "models"), "--proposals", "cnn", "--weights", str(w), "--min-score", "0",
                                   "--workers", "1"])
    assert res.exit_code == 0, res.output
    rec = json.loads((tmp_path / "out" / "scene" / "poses.json").read_text())
    assert {e["obj_id"] for e in rec.get("objects", rec.get("estimates", []))} <= {1, 9}
    # Both kinds of proposals together: the classical ones find the scene's duck and ape whatever
    # the barely trained network proposes.
    res = CliRunner().invoke(app, ["estimate", str(tmp_path / "scene.png"), "--library", str(lib), "--camera", str(tmp_path / "camera.json"),
                                   "--out", str(tmp_path / "both"), "--models", str(lmo_root / "models"), "--proposals", "cnn+classical",
                                   "--weights", str(w), "--workers", "1"])
    assert res.exit_code == 0, res.output
    rec = json.loads((tmp_path / "both" / "scene" / "poses.json").read_text())
    assert sorted(e["obj_id"] for e in rec.get("objects", rec.get("estimates", []))) == [1, 9]
    seg = Segmenter(w)
    with pytest.raises(FineposeError, match="none of the library"):
        seg.check_objects([12], "the library")
    for p in seg.proposals(image):
        assert p.source == "cnn" and p.candidates[0][0] in (1, 5, 9) and p.mask.shape == image.shape[:2]


def test_shipped_network():
    """The package ships the LM-O deconv network, small enough (<= 25 MB), loadable as fp32."""
    from finepose.cnn import shipped_weights

    p = shipped_weights()
    assert p.stat().st_size <= 25 * 2**20
    seg = Segmenter(p)
    assert (seg.spec.variant, seg.spec.backbone) == ("deconv", "resnet18")
    assert seg.spec.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
