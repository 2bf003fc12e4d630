"""Where the full tier loses its targets: a loss funnel over a synthetic BOP dataset (one with
``mask_visib/``) and a full-tier run of ``finepose eval`` on it.

    .venv/bin/python benchmarks/funnel.py DATASET LIBRARY RUN_DIR [--limit N] [--out funnel.md]

Per target (visible fraction >= 0.1) the first stage it fails, in the pipeline's order:
``proposal`` (a proposal's mask covers it: mask IoU >= 0.5 with its visible mask), ``candidate``
(such a proposal lists the true object), ``planned`` (such a proposal is among those refined),
``chosen`` (the true object ranks first among that proposal's candidates:
``pipeline.rank_candidates``), ``matched`` (the run's estimate matched to it has the
true object), ``within 6 deg``. Uses the pipeline's default options but those given with
``--option`` (as the run's ``finepose eval --option``); writes a markdown table
(overall and per object) and prints it.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path

import numpy as np

STAGES = ["proposal", "candidate", "planned", "chosen", "matched", "within 6 deg"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("library")
    ap.add_argument("run_dir")
    ap.add_argument("--limit", type=int, default=None, help="first N images only")
    ap.add_argument("--out", default=None, help="markdown file (default RUN_DIR/funnel.md)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="a PipelineOptions setting the run was made with (e.g. per_object=5, view_net=V.pt); repeatable")
    a = ap.parse_args()

    from threadpoolctl import threadpool_limits

    from finepose.cli import _parse_options
    from finepose.coarse.estimator import pipeline_settings
    from finepose.coarse.library import Library
    from finepose.data.bop import BopDataset
    from finepose.pipeline import PipelineOptions, _plan, classical_proposals, rank_candidates
    from finepose.propose.proposal import mask_iou

    threadpool_limits(1)
    ds = BopDataset(a.dataset)
    library = Library.load(a.library)
    models = ds.load_models()
    models = {o: m for o, m in models.items() if o in library.object_ids}
    given = _parse_options(a.option)
    opt = PipelineOptions(**pipeline_settings(given))
    if given:
        raise SystemExit(f"--option: not PipelineOptions settings: {', '.join(given)}")
    run = {}
    with open(Path(a.run_dir) / "per_target.csv") as f:
        for r in csv.DictReader(f):
            run[int(r["scene_id"]), int(r["im_id"]), int(r["gt_id"])] = r
    reached: dict[str, Counter] = {s: Counter() for s in STAGES}
    totals: Counter = Counter()
    images = list(ds.images())[: a.limit]
    for k, im in enumerate(images):
        image = im.read_rgb()
        props = classical_proposals(image, im.camera, library, models, opt)
        planned = {id(p) for p, _ in _plan(props, library, models, opt)}
        chosen: dict[int, int | None] = {}
        for g in im.gt:
            if g.visib_fract < 0.1 or g.obj_id not in models:
                continue
            vis = im.read_mask(g.gt_id)
            totals[g.obj_id] += 1
            over = [p for p in props if mask_iou(p.mask, vis) >= 0.5]
            cand = [p for p in over if g.obj_id in p.obj_ids]
            plan = [p for p in cand if id(p) in planned]
            for p in plan:
                if id(p) not in chosen:
                    ranked, _ = rank_candidates(p, image, im.camera, library, models, opt)
                    chosen[id(p)] = ranked[0] if ranked else None
            r = run.get((im.scene_id, im.im_id, g.gt_id))
            ok = [bool(over), bool(cand), bool(plan), any(chosen[id(p)] == g.obj_id for p in plan),
                  r is not None and r["est_obj_id"] not in ("", None) and int(float(r["est_obj_id"])) == g.obj_id,
                  r is not None and r["rot_err_sym_deg"] not in ("", None) and float(r["rot_err_sym_deg"]) < 6.0]
            # Cumulative: a stage counts only where every earlier one held (the last two come from
            # the run, which may succeed where this replay's earlier stages say no; those count as
            # reached up to where the replay failed).
            for s, good in zip(STAGES, np.cumprod(ok)):
                if good:
                    reached[s][g.obj_id] += 1
        print(f"\r{k + 1}/{len(images)} images", end="", flush=True)
    print()
    n = sum(totals.values())
    lines = ["| object | targets | " + " | ".join(STAGES) + " |", "| --- " * (len(STAGES) + 2) + "|"]
    lines.append(f"| all | {n} | " + " | ".join(f"{sum(reached[s].values()) / max(n, 1):.0%}" for s in STAGES) + " |")
    for o in sorted(totals):
        lines.append(f"| {o} | {totals[o]} | " + " | ".join(f"{reached[s][o] / totals[o]:.0%}" for s in STAGES) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(a.out) if a.out else Path(a.run_dir) / "funnel.md"
    opts = "".join(f" --option {o}" for o in a.option)
    out.write_text(f"Loss funnel (`benchmarks/funnel.py {a.dataset} {a.library} {a.run_dir}{opts}`), share of targets "
                   "reaching each stage:\n\n" + text)


if __name__ == "__main__":
    main()
