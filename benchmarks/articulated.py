"""Articulated fine alignment on synthetic images of the shipped articulated objects (issue #6).

Each case: one object at a random configuration (joint values uniform within the limits), seen
from a random viewpoint (elevation 15-75 deg, 450-900 mm, roll +-20 deg) over a natural photograph,
part of it hidden by a random grey box in a third of the cases. Start: the true pose turned 15 deg,
shifted 10% of the diameter sideways and 5% in depth, every joint off by 20 deg (clipped to its
limits). Runs: articulated refinement with the true visible mask, the same with the joints fixed
(rigid only, the thesis's Fig. 3.7 comparison), and articulated without the mask (GrabCut).

Success: rotation error < 5 deg, every joint error < 3 deg and MSPD < 5 px (MSPD on the articulated
vertices: the largest image distance between each vertex at the estimate and at the truth).

Usage: .venv/bin/python benchmarks/articulated.py [--cases 30] [--seed 0] [--out benchmarks/results/articulated]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    import cv2

    from finepose.data.synth import _photos
    from finepose.demo import demo_data_dir
    from finepose.evaluate.bench import perturb_pose
    from finepose.evaluate.metrics import rotation_error_deg
    from finepose.fine.articulated import refine_articulated, render_articulated
    from finepose.geometry import Camera, Viewpoint, viewpoint_to_pose
    from finepose.models.articulated import load_urdf
    from finepose.render.renderer import default_renderer

    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=30, help="cases per object")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/articulated")
    ap.add_argument("--rounds", type=int, default=12, help="refinement rounds")
    ap.add_argument("--rigid-rounds", type=int, default=0, help="first rounds with the joints held")
    args = ap.parse_args()
    r = default_renderer()
    cam = Camera.from_intrinsics(572.4, 572.4, 320.0, 240.0, 640, 480)
    photos = _photos()
    root = demo_data_dir().parent / "articulated"
    rows = []
    for name in ("scissors", "laptop", "ruler"):
        m = load_urdf(root / name / f"{name}.urdf")
        rng = np.random.default_rng([args.seed, len(name)])
        done = 0
        while done < args.cases:
            q = {j.name: float(rng.uniform(j.lower, j.upper)) for j in m.joints}
            vp = Viewpoint(float(rng.uniform(0, 360)), float(rng.uniform(15, 75)), float(rng.uniform(-20, 20)), float(rng.uniform(450, 900)))
            centre = np.array([320 + rng.uniform(-100, 100), 240 + rng.uniform(-70, 70)])
            truth = viewpoint_to_pose(vp, ray=cam.pixel_rays([centre])[0])
            res, _ = render_articulated(r, cam, m, truth, q, rgb=True)
            full = res.mask > 0
            if full.sum() < 400:
                continue
            p = photos[rng.integers(len(photos))]
            image = np.where(full[..., None], res.rgb, cv2.resize(p, (640, 480)))
            visible = full.copy()
            if rng.uniform() < 1 / 3:  # an occluder over part of the object
                ys, xs = np.nonzero(full)
                bw, bh = int(0.3 * np.ptp(xs)) + 4, int(0.3 * np.ptp(ys)) + 4
                x0, y0 = int(rng.choice(xs)) - bw // 2, int(rng.choice(ys)) - bh // 2
                sl = (slice(max(y0, 0), max(y0 + bh, 0)), slice(max(x0, 0), max(x0 + bw, 0)))
                image[sl] = int(rng.integers(60, 200))
                visible[sl] = False
            if visible.sum() < 300:
                continue
            init = perturb_pose(truth, m.diameter_at(q), rng, 15.0, 0.1, 0.05)
            q0 = m.clip_q({k: v + (1 if rng.uniform() < 0.5 else -1) * np.radians(20.0) for k, v in q.items()})
            uv_true = cam.project(truth.apply(m.vertices(q)))
            row = {"object": name, "case": done, "visible": float(visible.sum() / full.sum())}
            for mode, kw in (("articulated", dict(mask=visible)), ("rigid", dict(mask=visible, joints=False)), ("no-mask", {})):
                t0 = time.perf_counter()
                est = refine_articulated(image, cam, m, init, q0, rounds=args.rounds, rigid_rounds=args.rigid_rounds, **kw)
                dt = time.perf_counter() - t0
                if not est.ok:
                    row[mode] = {"ok": False, "time_s": dt}
                    continue
                qe = est.extra["joints"]
                uv = cam.project(est.pose.apply(m.vertices(qe)))
                row[mode] = {
                    "rot_deg": rotation_error_deg(est.pose.R, truth.R),
                    "joint_deg": max(abs(np.degrees(qe[k] - q[k])) for k in q),
                    "mspd_px": float(np.max(np.linalg.norm(uv - uv_true, axis=1))),
                    "time_s": dt, "ok": True,
                }
            rows.append(row)
            done += 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cases.json").write_text(json.dumps(rows, indent=1))
    lines = ["| object | run | cases | success (rot<5, joint<3, MSPD<5) | median joint err deg | median rot err deg | median MSPD px | median s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in ("scissors", "laptop", "ruler", "all"):
        sub = [r_ for r_ in rows if name == "all" or r_["object"] == name]
        for mode in ("articulated", "rigid", "no-mask"):
            res_ = [r_[mode] for r_ in sub]
            ok = [x for x in res_ if x["ok"]]
            succ = np.mean([x["ok"] and x["rot_deg"] < 5 and x["joint_deg"] < 3 and x["mspd_px"] < 5 for x in res_])
            med = (lambda k: float(np.median([x[k] for x in ok])) if ok else float("nan"))
            lines.append(f"| {name} | {mode} | {len(res_)} | {succ:.2f} | {med('joint_deg'):.1f} | {med('rot_deg'):.1f} | "
                         f"{med('mspd_px'):.1f} | {float(np.median([x['time_s'] for x in res_])):.2f} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
