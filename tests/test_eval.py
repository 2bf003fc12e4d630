import json
import math
import subprocess
import sys

import numpy as np
import pytest

from finepose import FineposeError
from finepose.data.bop import read_results_csv
from finepose.estimate import Estimate
from finepose.evaluate import metrics as M
from finepose.evaluate.bench import EvalConfig, perturb_pose, run_eval, select_jobs, target_rng
from finepose.evaluate.estimators import Estimator, register_estimator
from finepose.evaluate.report import write_outputs
from finepose.geometry import Pose


@register_estimator
class _OracleEstimator(Estimator):
    """Test-only: returns the true pose (refine, box) or every true instance (full); fails on image 36."""

    name = "_oracle"
    tiers = ("refine", "box", "full")

    def __init__(self, models, dataset=None, **kw):
        super().__init__(models, **kw)
        from finepose.data.bop import BopDataset

        self.ds = BopDataset(dataset)

    def _gt(self, camera, obj_id, init):
        for im in self.ds.images():
            for g in im.gt:
                if g.obj_id == obj_id and init is not None and np.linalg.norm(g.pose.t - init.t) < 0.3 * g.pose.t[2]:
                    return g.pose
        return None

    def estimate_target(self, image, camera, target):
        if target.init_pose is None:
            return Estimate(target.obj_id, None, failed="needs init")
        return Estimate(target.obj_id, self._gt(camera, target.obj_id, target.init_pose), score=1.0)

    def estimate_image(self, image, camera):
        im = next(i for i in self.ds.images() if np.array_equal(i.read_rgb(), image))
        if im.im_id == 36:
            raise RuntimeError("boom")
        return [Estimate(g.obj_id, g.pose, score=0.5) for g in im.gt] + [Estimate(1, Pose.from_rotvec([0, 0, 0], [9e2, 9e2, 5e3]), score=0.1)]


@register_estimator
class _PooledOracleEstimator(_OracleEstimator):
    """Test-only: the oracle, declaring that it can put several processes on one image."""

    name = "_pooled_oracle"
    processes_per_image = True

    def __init__(self, models, processes=1, **kw):
        super().__init__(models, **kw)
        self.processes = int(processes)


def test_full_tier_workers_go_to_each_image_when_the_estimator_can(lmo_dataset):
    """--workers 2 with an estimator that takes ``processes``: the images in turn, each with both
    processes, instead of two images at once; the same results."""
    cfg = EvalConfig(dataset=str(lmo_dataset.root), estimator="_pooled_oracle", tier="full", limit=2,
                     options={"dataset": str(lmo_dataset.root)})
    serial = run_eval(cfg)
    pooled = run_eval(cfg, workers=2)
    assert pooled.summary["timing"]["processes_per_image"] == 2 and pooled.summary["timing"]["workers"] == 1
    assert pooled.summary["options"]["processes"] == 2 and serial.summary["timing"]["processes_per_image"] == 1
    assert _without_time(pooled.rows) == _without_time(serial.rows)
    # Asked for as an option, the same count is reported.
    asked = EvalConfig(dataset=str(lmo_dataset.root), estimator="_pooled_oracle", tier="full", limit=2,
                       options={"dataset": str(lmo_dataset.root), "processes": "2"})
    assert run_eval(asked).summary["timing"]["processes_per_image"] == 2
    # Processes of its own on each image and Dask's workers do not go together: a clear error.
    both = EvalConfig(dataset=str(lmo_dataset.root), estimator="_pooled_oracle", tier="full", limit=2,
                      options={"dataset": str(lmo_dataset.root), "processes": "2"})
    with pytest.raises(FineposeError, match="option processes"):
        run_eval(both, workers=2)


def test_perturbation_is_exact():
    gt = Pose.from_rotvec([0.3, -0.2, 1.0], [50.0, -20.0, 900.0])
    for k in range(20):
        p = perturb_pose(gt, 150.0, np.random.default_rng(k), 15.0, 0.1, 0.05)
        assert M.rotation_error_deg(p.R, gt.R) == pytest.approx(15.0, abs=1e-9)
        d = p.t - gt.t
        assert np.hypot(d[0], d[1]) == pytest.approx(15.0)
        assert abs(d[2]) == pytest.approx(45.0)


def test_targets_follow_bop19(lmo_dataset):
    jobs, source = select_jobs(lmo_dataset)
    assert source.endswith("test_targets_bop19.json")
    targets = json.loads((lmo_dataset.root / "test_targets_bop19.json").read_text())
    assert sum(len(j.gt_ids) for j in jobs) == sum(t["inst_count"] for t in targets)
    assert [(j.scene_id, j.im_id) for j in jobs] == sorted((j.scene_id, j.im_id) for j in jobs)
    assert len(select_jobs(lmo_dataset, limit=3)[0]) == 3


def test_init_on_lmo_by_hand(lmo_dataset, lmo_models):
    out = run_eval(EvalConfig(dataset=str(lmo_dataset.root), estimator="init", limit=8, seed=3))
    m = out.summary["metrics"]
    assert m["rot_err_deg_median"] == pytest.approx(15.0, abs=1e-6)
    assert 0.4 < m["ar_mspd"] < 0.8 and 0.1 < m["ar_mssd"] < 0.4
    assert m["classification_accuracy"] is None and m["coarse_within_20deg"] is None and m["ar_vsd"] is None
    # Spot-check three targets against a computation from scratch, on every vertex.
    for row in out.rows[:: max(1, len(out.rows) // 3)][:3]:
        im = lmo_dataset.image(row["scene_id"], row["im_id"])
        g = im.gt[row["gt_id"]]
        model = lmo_models[g.obj_id]
        init = perturb_pose(g.pose, model.diameter_mm, target_rng(3, im.scene_id, im.im_id, g.gt_id), 15, 0.1, 0.05)
        np.testing.assert_allclose(row["est_t"], init.t)
        v = model.vertices.astype(float)
        e, t = init.apply(v), g.pose.apply(v)
        Rs, ts = model.symmetry_transforms()
        mssd = min(np.linalg.norm((v @ R.T + tt) @ g.pose.R.T + g.pose.t - e, axis=1).max() for R, tt in zip(Rs, ts))
        assert row["mssd_mm"] == pytest.approx(mssd, rel=0.02)  # the metric uses a 5000-point subsample
        K = im.camera.K
        pe, pt = e[:, :2] / e[:, 2:] * [K[0, 0], K[1, 1]], t[:, :2] / t[:, 2:] * [K[0, 0], K[1, 1]]
        if not model.has_symmetry:
            assert row["mspd_px"] == pytest.approx(np.linalg.norm(pe - pt, axis=1).max(), rel=0.02)
            assert row["add_mm"] == pytest.approx(np.linalg.norm(e - t, axis=1).mean(), rel=0.02)


def _without_time(rows):
    # JSON text, so that NaN compares equal to NaN.
    return json.dumps([{k: v for k, v in r.items() if k != "time_s"} for r in rows])


def test_workers_2_equals_workers_1(lmo_dataset):
    cfg = EvalConfig(dataset=str(lmo_dataset.root), estimator="init", limit=6, seed=1)
    serial = run_eval(cfg)
    parallel = run_eval(cfg, workers=2)
    assert parallel.summary["timing"]["workers"] == 2
    assert _without_time(parallel.rows) == _without_time(serial.rows)
    assert json.dumps(parallel.summary["metrics"]) == json.dumps(serial.summary["metrics"])


def test_full_tier_matching_and_failures(lmo_dataset, tmp_path):
    cfg = EvalConfig(dataset=str(lmo_dataset.root), estimator="_oracle", tier="full", limit=3,
                     options={"dataset": str(lmo_dataset.root)})
    out = run_eval(cfg)
    s = out.summary
    assert [f["im_id"] for f in s["failures"]] == [36]
    ok_rows = [r for r in out.rows if r["im_id"] != 36]
    assert all(r["mssd_mm"] < 1e-6 for r in ok_rows)
    assert all(r["mssd_mm"] == math.inf for r in out.rows if r["im_id"] == 36)
    n36 = sum(r["im_id"] == 36 for r in out.rows)
    assert s["metrics"]["detection_recall"] == pytest.approx(1 - n36 / len(out.rows))
    assert s["metrics"]["detection_precision"] < 1.0  # the far-away decoy in each image
    assert s["metrics"]["classification_accuracy"] == pytest.approx(len(ok_rows) / len(out.rows))
    write_outputs(out, tmp_path / "out", overlays=2)
    back = read_results_csv(tmp_path / "out" / "results.csv")
    # Every estimate of the images that ran is a result, matched or not (BOP results list all).
    ok_images = sorted({(r["scene_id"], r["im_id"]) for r in ok_rows})
    assert len(back) == sum(len(lmo_dataset.image(*k).gt) + 1 for k in ok_images)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    for key in ("dataset", "estimator", "tier", "n_images", "n_targets", "metrics", "timing"):
        assert key in summary
    for key in ("ar_mssd", "ar_mspd", "ar_vsd", "recall_adds_0.1d", "rot_err_deg_median", "trans_err_mm_median",
                "within_5deg_5cm", "within_6deg", "coarse_within_20deg", "viewpoint_mpe", "classification_accuracy"):
        assert key in summary["metrics"]
    for key in ("per_object_s_median", "per_object_s_p90", "per_image_s_median", "workers"):
        assert key in summary["timing"]
    html = (tmp_path / "out" / "report.html").read_text()
    assert "cdf.png" in html and html.count("overlays/") == 2
    assert (tmp_path / "out" / "cdf.png").stat().st_size > 1000


def test_synthetic_dataset_with_depth_gives_vsd(tmp_path, lmo_models, renderer):
    from finepose.data.synth import SynthConfig, generate

    root = generate({k: lmo_models[k] for k in (1, 9)}, tmp_path / "syn", SynthConfig(scenes=1, images_per_scene=2, objects=(2, 2)), renderer)
    out = run_eval(EvalConfig(dataset=str(root), estimator="init", oracle_mask=True))
    assert 0.0 <= out.summary["metrics"]["ar_vsd"] < 1.0
    assert out.summary["targets"].startswith("every instance")


def test_bad_eval_requests(lmo_dataset):
    with pytest.raises(FineposeError, match="unknown estimator"):
        run_eval(EvalConfig(dataset=str(lmo_dataset.root), estimator="nope"))
    with pytest.raises(FineposeError, match="supports tier refine"):
        run_eval(EvalConfig(dataset=str(lmo_dataset.root), estimator="init", tier="full"))
    with pytest.raises(FineposeError, match="--tier"):
        run_eval(EvalConfig(dataset=str(lmo_dataset.root), estimator="init", tier="weird"))
    out = run_eval(EvalConfig(dataset=str(lmo_dataset.root), estimator="init", limit=1, oracle_mask=True))
    assert "mask_visib" in out.summary["failures"][0]["error"]


def test_eval_command(tmp_path, lmo_root):
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "eval", str(lmo_root), "--estimator", "init", "--tier", "refine",
                        "--out", str(tmp_path / "ev"), "--limit", "2"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "ar_mspd" in r.stdout
    assert (tmp_path / "ev" / "report.html").is_file()
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "eval", str(lmo_root), "--estimator", "init", "--tier", "box",
                        "--out", str(tmp_path / "ev2")], capture_output=True, text=True)
    assert r.returncode == 2 and "supports tier refine" in r.stderr and not (tmp_path / "ev2").exists()


def test_fine_estimator_is_deterministic_across_workers(lmo_dataset):
    """GrabCut and k-means inside refine must not depend on what a worker process did before."""
    cfg = EvalConfig(dataset=str(lmo_dataset.root), estimator="fine", limit=2, options={"features": "ensemble"})
    serial = run_eval(cfg)
    parallel = run_eval(cfg, workers=2)
    assert _without_time(serial.rows) == _without_time(parallel.rows)


@register_estimator
class _TableEstimator(Estimator):
    """Test-only: keeps the table planes the full tier gives it, finds nothing."""

    name = "_table"
    tiers = ("full",)
    takes_table = True
    seen: list = []

    def estimate_image(self, image, camera, table=None):
        _TableEstimator.seen.append(table)
        return []


def test_oracle_table_is_the_plane_the_objects_rest_on(tmp_path, lmo_models, renderer, lmo_dataset):
    from finepose.coarse.plane import plane_misfit, resting_shape
    from finepose.data.bop import BopDataset
    from finepose.data.synth import SynthConfig, generate

    models = {k: lmo_models[k] for k in (1, 9)}
    root = generate(models, tmp_path / "syn", SynthConfig(scenes=1, images_per_scene=2, objects=(2, 2)), renderer)
    _TableEstimator.seen.clear()
    run_eval(EvalConfig(dataset=str(root), estimator="_table", tier="full", oracle_table=True))
    assert len(_TableEstimator.seen) == 2
    for table, im in zip(_TableEstimator.seen, BopDataset(root).images()):
        for g in im.gt:
            depth, tilt, _ = plane_misfit(table, resting_shape(models[g.obj_id]), g.pose.R[None], g.pose.t[None])
            assert depth[0] < 1e-3 and tilt[0] < 0.1
    with pytest.raises(FineposeError, match="--oracle-table is for the full tier"):
        run_eval(EvalConfig(dataset=str(root), estimator="init", oracle_table=True))
    # Real LM-O has no table pose: the plane most annotated objects rest on by their true poses.
    _TableEstimator.seen.clear()
    run_eval(EvalConfig(dataset=str(lmo_dataset.root), estimator="_table", tier="full", oracle_table=True, limit=2))
    for table, im in zip(_TableEstimator.seen, lmo_dataset.images()):
        misfits = [plane_misfit(table, resting_shape(lmo_models[g.obj_id]), g.pose.R[None], g.pose.t[None]) for g in im.gt]
        # Most of the 8 objects, within a few deg and mm: the real objects sit on the table a little off their resting poses.
        assert sum(depth[0] < 0.02 and tilt[0] < 6.0 for depth, tilt, _ in misfits) >= 5
