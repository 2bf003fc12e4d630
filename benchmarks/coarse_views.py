"""The coarse stage alone, with the true visible masks (or the classical proposals'): how often a hypothesis within 20 deg of the
truth is among the best 1 / 3 / 5 of the true object's, and how often the best hypothesis over all
the library's objects is of the true object, without and with a view network at several weights.

    .venv/bin/python benchmarks/coarse_views.py DATASET LIBRARY [--view-net V.pt] [--weights 1,2,4] [--limit N] [--out F.md]

Targets: every annotated object at least 10% visible (symmetric objects: the nearest symmetric
pose). The box is the visible mask's; the box variants are searched as in the pipeline. With
``--masks proposals`` each target gets instead the mask and box of the classical proposal that
covers it best (mask IoU >= 0.5, as the pipeline proposes them); targets without one are left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("library")
    ap.add_argument("--view-net", default=None)
    ap.add_argument("--weights", default="1,2,4", help="view weights to try (with --view-net)")
    ap.add_argument("--limit", type=int, default=None, help="first N images only")
    ap.add_argument("--out", default=None, help="markdown file to write")
    ap.add_argument("--masks", choices=["true", "proposals"], default="true",
                    help="the targets' true visible masks, or the covering classical proposals' masks and boxes")
    a = ap.parse_args()

    from threadpoolctl import threadpool_limits

    from finepose.cnn.views import load_view_scorer, model_symmetries
    from finepose.coarse.identify import coarse_hypotheses
    from finepose.coarse.library import Library
    from finepose.data.bop import BopDataset
    from finepose.pipeline import classical_proposals
    from finepose.propose.proposal import covering_proposal, mask_box

    lib = Library.load(a.library)
    ds = BopDataset(a.dataset)
    models = ds.load_models()
    syms = model_symmetries(models)
    variants: dict[str, dict] = {"exemplars alone": {}}
    if a.view_net:
        scorer = load_view_scorer(a.view_net, lib)
        variants["network alone"] = dict(appearance_weight=0.0, iou_weight=0.0, colour_layout_weight=0.0, view_scores=scorer, view_weight=1.0)
        for w in (float(x) for x in a.weights.split(",")):
            variants[f"exemplars + {w:g} x network"] = dict(view_scores=scorer, view_weight=w)
    rows: dict[str, list] = {k: [] for k in variants}
    with threadpool_limits(1):
        for n, im in enumerate(ds.images()):
            if a.limit is not None and n >= a.limit:
                break
            image = im.read_rgb()
            if a.masks == "proposals":
                props = classical_proposals(image, im.camera, lib, models)
            for g in im.gt:
                if g.visib_fract < 0.1 or g.obj_id not in lib.obj_ids:
                    continue
                m = im.read_mask(g.gt_id)
                box = mask_box(m)
                if a.masks == "proposals":
                    p = covering_proposal(props, m)
                    if p is None:
                        continue
                    m, box = p.mask, p.box

                def err(R):
                    return min(np.degrees(np.arccos(np.clip((np.trace(R.T @ g.pose.R @ S) - 1) / 2, -1, 1))) for S in syms[g.obj_id])

                for k, kw in variants.items():
                    hs = coarse_hypotheses(lib, image, im.camera, box, obj_ids=[g.obj_id], top_k=5, mask=m, box_search=True, **kw)
                    e = [err(h.pose.R) for h in hs]
                    best = coarse_hypotheses(lib, image, im.camera, box, top_k=1, mask=m, box_search=True, **kw)[0]
                    rows[k].append((e[0] < 20, min(e[:3]) < 20, min(e) < 20, best.obj_id == g.obj_id))
    which = "the true visible masks" if a.masks == "true" else "the covering proposals' masks"
    lines = [f"Coarse stage with {which} "
             f"(`benchmarks/coarse_views.py {a.dataset} {a.library}"
             + (f" --view-net {a.view_net}" if a.view_net else "") + (f" --limit {a.limit}" if a.limit else "")
             + (" --masks proposals" if a.masks == "proposals" else "") + "`), "
             f"{len(rows['exemplars alone'])} targets:", "",
             "| score | within 20 deg: best | best 3 | best 5 | best over all objects is the true object |", "| --- | --- | --- | --- | --- |"]
    for k, r in rows.items():
        v = np.array(r, float).mean(axis=0)
        lines.append(f"| {k} | {v[0]:.3f} | {v[1]:.3f} | {v[2]:.3f} | {v[3]:.3f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
