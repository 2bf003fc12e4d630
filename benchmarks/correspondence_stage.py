"""Table 3.1 at the correspondence stage: how good is each shape feature's set of correspondences,
and the ensemble's, before LM-ICP refines the pose?

    .venv/bin/python benchmarks/correspondence_stage.py DATASET --out DIR [--limit N]

For every target of the refine tier (the truth turned 15 deg and shifted 0.1 d / 0.05 z, seed 0,
the same starts as ``finepose eval``) with its oracle visible mask (the other objects' masks as
occluders), each source's anchors are found at the start as :func:`finepose.fine.refine` finds them
(:func:`~finepose.fine.refine.feature_anchors`: matches, PROSAC, and for the ensemble the k-means
agreement of the three), then the pose they alone give (``cv2.solvePnP`` from the start, iterative).
Reported per source: anchors kept, the share of anchors within 3 px of where the truth puts their
model point, and the RE / RMSE (the thesis's, normalised contour coordinates) and rotation error
of the correspondence pose. ``finepose eval`` / ``fine_alignment.py`` measure the same sources
after LM-ICP. Writes DIR/correspondence_stage.md, DIR/correspondence_stage.json (the summary) and
DIR/correspondence_stage_rows.json (per target).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from finepose.data.bop import BopDataset
from finepose.errors import FineposeError
from finepose.evaluate.bench import perturb_pose, select_jobs, target_rng
from finepose.evaluate.metrics import rotation_error_deg
from finepose.fine.ensemble import SOURCES
from finepose.fine.evidence import gather_evidence
from finepose.fine.refine import evidence_re_rmse, feature_anchors
from finepose.geometry.pose import Pose
from finepose.render.contour import model_contour
from finepose.render.renderer import default_renderer

N_POINTS = 120  # refine's default
CORRECT_PX = 3.0
LABELS = {"bhog": "Buffer of HOG", "shape-context": "Shape context", "chamfer": "Chamfer (MF)", "ensemble": "Ensemble"}


def pose_from_anchors(anchors, camera, start: Pose) -> Pose | None:
    """The pose the anchors (model points (N, 3) mm, image points (N, 2) px) alone give, from ``start``."""
    import cv2

    obj, img = anchors
    if len(obj) < 6:
        return None
    ok, rvec, tvec = cv2.solvePnP(np.ascontiguousarray(obj, np.float64), np.ascontiguousarray(img, np.float64), camera.K, None,
                                  cv2.Rodrigues(start.R)[0], start.t.reshape(3, 1).copy(), useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or tvec[2, 0] <= 0:
        return None
    return Pose(cv2.Rodrigues(rvec)[0], tvec.ravel())


def contour_error(renderer, camera, model, pose: Pose, ev) -> tuple[float, float]:
    """RE and RMSE of the model's contour at ``pose`` against the observed one, as ``refine`` reports them."""
    return evidence_re_rmse(model_contour(renderer, camera, model, pose, N_POINTS), ev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--limit", type=int, default=None, help="first N images only")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    ds = BopDataset(args.dataset)
    models = ds.load_models()
    proxies = {k: m.proxy() for k, m in models.items()}
    jobs, _ = select_jobs(ds, limit=args.limit)
    renderer = default_renderer()
    names = list(SOURCES) + ["ensemble"]
    rows: list[dict] = []
    for job in jobs:
        im = ds.image(job.scene_id, job.im_id)
        masks = {g.gt_id: im.read_mask(g.gt_id, visible=True) for g in im.gt}
        if any(m is None for m in masks.values()):
            raise SystemExit(f"{im.scene_dir}: the oracle masks need mask_visib/ (run: finepose bop gt-masks {args.dataset})")
        seen = np.logical_or.reduce(list(masks.values()))
        for g in (im.gt[i] for i in job.gt_ids):
            model = proxies[g.obj_id]
            rng = target_rng(args.seed, im.scene_id, im.im_id, g.gt_id)
            start = perturb_pose(g.pose, models[g.obj_id].diameter_mm, rng, 15.0, 0.1, 0.05)
            try:
                ev = gather_evidence(masks[g.gt_id], tuple(g.bbox_visib) if g.bbox_visib else None, N_POINTS, seen & ~masks[g.gt_id])
            except FineposeError as exc:  # a mask too small to align: refine fails on it too
                rows.append({"scene_id": im.scene_id, "im_id": im.im_id, "gt_id": g.gt_id, "obj_id": g.obj_id, "skipped": str(exc)})
                continue
            row = {"scene_id": im.scene_id, "im_id": im.im_id, "gt_id": g.gt_id, "obj_id": g.obj_id}
            re0, rmse0 = contour_error(renderer, im.camera, model, start, ev)
            row["start"] = {"re": re0, "rmse": rmse0, "rot_err_deg": rotation_error_deg(start.R, g.pose.R)}
            for name in names:
                t0 = time.perf_counter()
                anchors, _ = feature_anchors(renderer, im.camera, model, start, ev, name, N_POINTS)
                pose = pose_from_anchors(anchors, im.camera, start) if anchors is not None else None
                dt = time.perf_counter() - t0
                rec = {"anchors": 0 if anchors is None else len(anchors[0]), "time_s": dt}
                if anchors is not None:
                    err = np.linalg.norm(im.camera.project(g.pose.apply(anchors[0])) - anchors[1], axis=1)
                    rec["correct"] = float(np.mean(err <= CORRECT_PX))
                    rec["median_err_px"] = float(np.median(err))
                if pose is None:
                    rec["failed"] = True
                    pose = start  # nothing to solve from: the start stands
                rec["re"], rec["rmse"] = contour_error(renderer, im.camera, model, pose, ev)
                rec["rot_err_deg"] = rotation_error_deg(pose.R, g.pose.R)
                row[name] = rec
            rows.append(row)
        print(f"scene {im.scene_id} image {im.im_id}: {len(rows)} targets", flush=True)

    done = [r for r in rows if "skipped" not in r]

    def stat(name: str, key: str, fn=np.mean) -> float:
        v = [r[name][key] for r in done if key in r[name] and np.isfinite(r[name][key])]
        return float(fn(v)) if v else float("nan")

    summary = {"dataset": str(args.dataset), "targets": len(done), "skipped": len(rows) - len(done), "correct_px": CORRECT_PX,
               "start": {k: stat("start", k) for k in ("re", "rmse")} | {"rot_err_deg_median": stat("start", "rot_err_deg", np.median)}}
    for name in names:
        summary[name] = {"anchors_median": stat(name, "anchors", np.median), "correct_mean": stat(name, "correct"),
                         "median_err_px_median": stat(name, "median_err_px", np.median), "re": stat(name, "re"), "rmse": stat(name, "rmse"),
                         "rot_err_deg_median": stat(name, "rot_err_deg", np.median),
                         "within_5deg": float(np.mean([r[name]["rot_err_deg"] < 5 for r in done])),
                         "failed": int(sum(bool(r[name].get("failed")) for r in done)), "time_s_median": stat(name, "time_s", np.median)}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "correspondence_stage.json").write_text(json.dumps(summary, indent=1))
    (args.out / "correspondence_stage_rows.json").write_text(json.dumps(rows))
    lines = [f"Dataset `{args.dataset}`, {len(done)} targets, oracle visible masks, start 15 deg / 0.1 d / 0.05 z (seed "
             f"{args.seed}). The pose from each source's anchors alone (PnP from the start), before LM-ICP; RE and RMSE in "
             "normalised contour coordinates, mean over targets; correct: share of anchors within "
             f"{CORRECT_PX:g} px of where the true pose puts their model point.", "",
             "| source | anchors (median) | correct | RE | RMSE | rotation error (median) | within 5 deg | no pose | s (median) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
             f"| the start | – | – | {summary['start']['re']:.4f} | {summary['start']['rmse']:.4f} | "
             f"{summary['start']['rot_err_deg_median']:.1f} deg | – | – | – |"]
    for name in names:
        s = summary[name]
        lines.append(f"| {LABELS[name]} | {s['anchors_median']:.0f} | {s['correct_mean']:.3f} | {s['re']:.4f} | {s['rmse']:.4f} | "
                     f"{s['rot_err_deg_median']:.1f} deg | {s['within_5deg']:.3f} | {s['failed']} | {s['time_s_median']:.3f} |")
    (args.out / "correspondence_stage.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
