"""Which misses of a refine-tier ``finepose eval`` run the image cannot tell from the truth.

A target misses when its symmetry-aware rotation error is 5 deg or more, MSPD is 5 px or more, or
(articulated objects) a joint is 3 deg (or mm) or more off. Some misses put the object on the very
same pixels as the truth: a flat object tilted while seen face-on, a chain of alike links read
from its other end or turned over, a nearly round object turned about its near-axis.
For every target this measures the *projected surface distance*: the object's surface sampled
densely (area-weighted, the same samples for both) at the estimated and at the true pose and joint
values, projected, and the 95th percentile of the nearest-neighbour distances (px) between the two
point sets both ways (an image-space ADD-S that an end or a link moved by a few pixels does not
average away). Misses below ``--same-px`` (default 1.5 px: what a 3 px shift along a 340 mm ruler
at 800 mm gives; the ruler turned over gives 1.1 px) are counted as
explaining the image as well as the truth does. With ``--oracle-mask`` runs, the other misses are
also checked against the evidence the estimator had: the silhouette IoU with the object's visible
mask (the other objects' masks may hide it) at the estimate and at the truth; where the estimate's
is at least the truth's less 0.005, the mask itself prefers (or ties with) the wrong pose — a
thing not annotated hides part of the object (the synthetic distractors), or the object is so
small that a pixel of outline is a few percent of its depth — and no score on it could pick the
truth.

Usage: .venv/bin/python benchmarks/ambiguity.py EVAL_OUT_DIR [--same-px 1.5] [--samples 4000]
Prints a markdown table per object and writes ``ambiguity.json`` into EVAL_OUT_DIR.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from finepose.data.bop import BopDataset
from finepose.evaluate.metrics import project_points
from finepose.fine.articulated import silhouette_iou_articulated
from finepose.fine.refine import silhouette_iou
from finepose.geometry.pose import Pose
from finepose.models.articulated import ArticulatedModel
from finepose.render.renderer import default_renderer


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-weighted surface samples of a mesh as (face index (n,), barycentric (n, 3)), so
    that the same samples can be placed on the mesh in another configuration."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(faces), n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return face, np.column_stack([1 - u - v, u, v])


def projected_surface_distance(model, K: np.ndarray, est: tuple, gt: tuple, n: int = 4000) -> float:
    """95th percentile (px) of the nearest-neighbour distances, both ways, between the object's
    projected surface samples at ``est`` and at ``gt`` = (R (3, 3), t (3,) mm, joints): an
    image-space ADD-S that a part of the object moved by a few pixels does not average away. For a
    rigid model the joints are ignored."""
    pts = []
    face = bary = None
    for R, t, q in (est, gt):
        posed = model.posed(q) if isinstance(model, ArticulatedModel) else model
        V, F = np.asarray(posed.vertices, np.float64), np.asarray(posed.faces)
        if face is None:
            face, bary = surface_samples(V, F, n)
        P = np.einsum("nk,nkc->nc", bary, V[F[face]])
        pts.append(project_points(P @ np.asarray(R).T + np.asarray(t), K))
    d1 = cKDTree(pts[1]).query(pts[0])[0]
    d2 = cKDTree(pts[0]).query(pts[1])[0]
    return float(np.percentile(np.concatenate([d1, d2]), 95))


def mask_ious(renderer, image, visible: dict, gt_id: int, model, est: tuple, gt: tuple) -> tuple[float, float]:
    """Silhouette IoU with target ``gt_id``'s visible mask at ``est`` and at ``gt`` (R, t, joints);
    ``visible`` holds the image's visible masks by gt id, the other targets' counted as hiding it
    (as ``--oracle-mask`` gives them)."""
    mask = visible[gt_id]
    hidden = np.logical_or.reduce([v for k, v in visible.items() if k != gt_id] + [np.zeros_like(mask)])
    out = []
    for R, t, q in (est, gt):
        pose = Pose(np.asarray(R), np.asarray(t))
        if isinstance(model, ArticulatedModel):
            out.append(silhouette_iou_articulated(renderer, image.camera, model, pose, model.check_q(q, "joints"), mask, hidden))
        else:
            out.append(silhouette_iou(renderer, image.camera, model, pose, mask, hidden))
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--same-px", type=float, default=1.5)
    ap.add_argument("--samples", type=int, default=4000)
    a = ap.parse_args()
    summary = json.loads((a.run / "summary.json").read_text())
    ds = BopDataset(summary["dataset"], summary.get("split", "test"))
    models = ds.load_models()
    with (a.run / "per_target.csv").open() as f:
        rows = list(csv.DictReader(f))
    num = (lambda r, k: float(r[k]) if r[k] not in ("", None) else np.inf)
    oracle = bool(summary.get("oracle_mask"))
    renderer = default_renderer() if oracle else None
    images: dict = {}  # (scene, image) -> the dataset image
    visibles: dict = {}  # (scene, image) -> its visible masks by gt id (read when first needed)

    def image_at(key):
        if key not in images:
            images[key] = ds.image(*key)
        return images[key]

    per: dict[str, dict[str, int]] = {}
    adds_miss = adds_prefers = 0
    split = (lambda s: [float(x) for x in s.split()])
    for r in rows:
        m = models[int(r["obj_id"])]
        c = per.setdefault(r["obj_id"], {"targets": 0, "success": 0, "same_image": 0, "mask_prefers": 0})
        c["targets"] += 1
        if not r["est_R"]:
            continue
        key = (int(r["scene_id"]), int(r["im_id"]))
        joints = (lambda k: json.loads(r[k]) if r.get(k) else {})
        est = (np.reshape(split(r["est_R"]), (3, 3)), split(r["est_t"]), joints("est_joints"))
        gt = (np.reshape(split(r["gt_R"]), (3, 3)), split(r["gt_t"]), joints("gt_joints"))
        ious: list = []

        def mask_prefers() -> bool:
            """The mask's IoU at the estimate is at least the truth's less 0.005 (computed once)."""
            if not ious:
                im = image_at(key)
                if key not in visibles:
                    visibles[key] = {g.gt_id: im.read_mask(g.gt_id, visible=True) for g in im.gt}
                ious.extend(mask_ious(renderer, im, visibles[key], int(r["gt_id"]), m, est, gt))
            return ious[0] >= ious[1] - 0.005

        if oracle and r.get("adds_mm") and float(r["adds_mm"]) > 0.1 * float(r["diameter_mm"]):
            adds_miss += 1
            adds_prefers += mask_prefers()
        joints_ok = num(r, "joint_err_max") < 3 if r.get("joint_err_max") not in (None, "") else True
        if num(r, "rot_err_sym_deg") < 5 and joints_ok and num(r, "mspd_px") < 5:
            c["success"] += 1
            continue
        if projected_surface_distance(m, image_at(key).camera.K, est, gt, a.samples) < a.same_px:
            c["same_image"] += 1
        elif oracle:
            c["mask_prefers"] += mask_prefers()
    cols = "| object | targets | success | misses | misses on the same pixels (< {:g} px) | success or same pixels |".format(a.same_px)
    if oracle:
        cols += " other misses the mask prefers | success, same pixels or mask prefers |"
    print(cols)
    print("| --- " * (cols.count("|") - 1) + "|")
    tot = {"targets": 0, "success": 0, "same_image": 0, "mask_prefers": 0}
    for c in per.values():
        for k in tot:
            tot[k] += c[k]
    for name, c in [*((f"{o} {models[int(o)].name}", c) for o, c in sorted(per.items(), key=lambda kv: int(kv[0]))), ("all", tot)]:
        miss = c["targets"] - c["success"]
        line = (f"| {name} | {c['targets']} | {c['success'] / max(c['targets'], 1):.3f} | {miss} | {c['same_image']} | "
                f"{(c['success'] + c['same_image']) / max(c['targets'], 1):.3f} |")
        if oracle:
            line += f" {c['mask_prefers']} | {(c['success'] + c['same_image'] + c['mask_prefers']) / max(c['targets'], 1):.3f} |"
        print(line)
    if oracle and adds_miss:
        print(f"\nADD-S(0.1 d) misses: {adds_miss}, of which the mask prefers (or ties with) the estimate: {adds_prefers}")
    (a.run / "ambiguity.json").write_text(json.dumps({"same_px": a.same_px, "per_object": per, "all": tot,
                                                      "adds_misses": adds_miss, "adds_misses_mask_prefers": adds_prefers}, indent=1))


if __name__ == "__main__":
    main()
