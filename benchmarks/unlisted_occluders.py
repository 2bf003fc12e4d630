"""How much of each target something unannotated hides, and how a refine-tier run fared on those.

    .venv/bin/python benchmarks/unlisted_occluders.py DATASET [RUN_DIR ...] [--min-hidden 0.05] [--out FILE.json]

For every target of a BOP dataset with ``mask_visib/`` (e.g. from ``finepose synth``, whose scenes
hold distractor shapes that no annotation lists), the share of its whole rendered silhouette that
no annotated object's visible mask covers: what hides it there is not among the oracle masks'
occluders (``finepose eval --oracle-mask`` gives the other annotated objects' masks only). With
run directories of ``finepose eval`` (their ``per_target.csv``), the within-5-deg-and-5-px and
ADD-S(0.1 d) counts among the targets hidden so by more than ``--min-hidden`` and among the rest.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def hidden_by_unlisted(dataset: str) -> dict[tuple[int, int, int], float]:
    """(scene, image, gt id) -> share (0..1) of the target's rendered silhouette that no annotated
    visible mask covers."""
    from finepose.data.bop import BopDataset
    from finepose.render.renderer import default_renderer

    ds = BopDataset(dataset)
    models = ds.load_models()
    renderer = default_renderer()
    out = {}
    for im in ds.images():
        masks = {g.gt_id: im.read_mask(g.gt_id, visible=True) for g in im.gt}
        if any(m is None for m in masks.values()):
            raise SystemExit(f"{im.scene_dir}: needs mask_visib/ (run: finepose bop gt-masks {dataset})")
        seen = np.logical_or.reduce(list(masks.values()))
        for g in im.gt:
            whole = renderer.render_mask(im.camera, models[g.obj_id], g.pose)
            out[(im.scene_id, im.im_id, g.gt_id)] = float((whole & ~seen).sum() / max(1, whole.sum()))
    return out


def _number(cell: str) -> float:
    """A per_target.csv cell as a number (a failed target's empty cells: infinitely wrong)."""
    return float(cell) if cell not in ("", "nan") else float("inf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("runs", nargs="*", help="finepose eval output directories (per_target.csv)")
    ap.add_argument("--min-hidden", type=float, default=0.05)
    ap.add_argument("--out", type=Path, default=None, help="JSON with the per-target shares and the counts")
    a = ap.parse_args()
    shares = hidden_by_unlisted(a.dataset)
    hit = {k for k, v in shares.items() if v > a.min_hidden}
    summary = {"dataset": a.dataset, "targets": len(shares), "min_hidden": a.min_hidden, "hidden": len(hit), "runs": {}}
    print(f"{a.dataset}: {len(hit)} of {len(shares)} targets more than {a.min_hidden:.0%} hidden by something unannotated")
    for run in a.runs:
        rows = list(csv.DictReader(open(Path(run) / "per_target.csv")))
        counts = {"hidden": [0, 0, 0], "rest": [0, 0, 0]}  # targets, within 5 deg & 5 px, ADD-S(0.1 d)
        for r in rows:
            key = (int(r["scene_id"]), int(r["im_id"]), int(r["gt_id"]))
            rot, mspd, adds, diameter = (_number(r[c]) for c in ("rot_err_sym_deg", "mspd_px", "adds_mm", "diameter_mm"))
            c = counts["hidden" if key in hit else "rest"]
            c[0] += 1
            c[1] += rot < 5 and mspd < 5
            c[2] += adds < 0.1 * diameter
        summary["runs"][run] = counts
        for k, (n, ok55, okadds) in counts.items():
            print(f"  {run} {k:6s}: {n} targets, 5 deg & 5 px {ok55} ({ok55 / max(n, 1):.0%}), ADD-S {okadds} ({okadds / max(n, 1):.0%})")
    if a.out:
        summary["shares"] = {f"{s} {i} {g}": v for (s, i, g), v in sorted(shares.items())}
        a.out.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
