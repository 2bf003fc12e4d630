"""Fine alignment benchmarks after the thesis: Table 3.1 (RE, RMSE and time per object for each shape
feature alone and for the ensemble), Fig. 3.4 (alignment error against LM-ICP iteration, per feature)
and Fig. 3.5b (CDF of the rotation error after refinement).

    .venv/bin/python benchmarks/fine_alignment.py DATASET --out DIR [--limit N] [--oracle-mask] [--workers 2] [--alignment-only] [--init-rot-deg 15] [--rows]

Every run is the refine tier of ``finepose eval`` (init 15 deg / 0.1 / 0.05, seed 0; ``--init-rot-deg`` for other turns) with
``--estimator fine --option features=F``. Writes DIR/table_3_1.md, DIR/fig_3_4.png, DIR/fig_3_5b.png
and DIR/summary.json. ``--alignment-only``: the thesis's setting, the features' anchors, PROSAC and
LM-ICP from the one start, without what ``refine`` adds after it (the restart hypotheses, the local
search, the depth search, the unfaded and shading finishes, the T-junction check: ``ALIGNMENT_ONLY``), which all
features share and which wash out their differences.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from finepose.evaluate.bench import EvalConfig, run_eval
from finepose.evaluate.report import per_target_csv

FEATURES = ["bhog", "shape-context", "chamfer", "ensemble", "none"]
# refine's options that leave the alignment of the thesis alone (its restarts and finishes off).
ALIGNMENT_ONLY = {"hypotheses": "false", "local_search_deg": "none", "depth_search_frac": "0",
                  "unfaded_finish_iterations": "0", "shading_finish_deg": "none", "shading_depth_px": "0",
                  "junction_check": "false"}
LABELS = {"bhog": "Buffer of HOG", "shape-context": "Shape context", "chamfer": "Chamfer (MF)",
          "ensemble": "Ensemble", "none": "Contour ICP only"}


def _finish(plt, fig, ax, xlabel: str, ylabel: str, path: Path) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--oracle-mask", action="store_true")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--features", default=",".join(FEATURES))
    ap.add_argument("--hypotheses", choices=["auto", "true", "false"], default="auto",
                    help="refine's hypotheses option (auto: its default, on when a mask is given)")
    ap.add_argument("--init-rot-deg", type=float, default=15.0,
                    help="the starting poses' rotation error (deg; the issue's figures: 15)")
    ap.add_argument("--alignment-only", action="store_true",
                    help="the features, PROSAC and LM-ICP from the one start alone (ALIGNMENT_ONLY options)")
    ap.add_argument("--rows", action="store_true", help="also write each feature's per-target rows to DIR/per_target_F.csv (the columns of finepose eval's per_target.csv)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    feats = args.features.split(",")
    base = dict(ALIGNMENT_ONLY) if args.alignment_only else {}
    if args.hypotheses != "auto":
        base["hypotheses"] = args.hypotheses
    runs = {}
    for f in feats:
        cfg = EvalConfig(dataset=args.dataset, estimator="fine", limit=args.limit, oracle_mask=args.oracle_mask, init_rot_deg=args.init_rot_deg,
                         options={"features": f, **base})
        out = run_eval(cfg, workers=args.workers)
        runs[f] = out
        if args.rows:
            (args.out / f"per_target_{f}.csv").write_text(per_target_csv(out.rows))
        m = out.summary["metrics"]
        print(f"{f:14s} AR_MSPD {m['ar_mspd']:.3f} AR_MSSD {m['ar_mssd']:.3f} ADD-S {m['recall_adds_0.1d']:.3f} "
              f"median rot {m['rot_err_deg_median']}", flush=True)

    obj_ids = sorted({r["obj_id"] for out in runs.values() for r in out.rows})
    lines = ["| object | " + " | ".join(f"{LABELS[f]} RE / RMSE / s" for f in feats) + " |",
             "| --- | " + " | ".join("---" for _ in feats) + " |"]

    def cell(rows):
        re = np.array([r["re"] for r in rows if np.isfinite(r["re"])])
        rmse = np.array([r["rmse"] for r in rows if np.isfinite(r["rmse"])])
        t = np.array([r["time_s"] for r in rows])
        return f"{np.mean(re):.5f} / {np.mean(rmse):.5f} / {np.median(t):.2f}" if len(re) else "–"

    for o in obj_ids + ["all"]:
        row = [str(o)]
        for f in feats:
            rows = [r for r in runs[f].rows if r["visib_fract"] >= 0.1 and (o == "all" or r["obj_id"] == o)]
            row.append(cell(rows))
        lines.append("| " + " | ".join(row) + " |")
    acc = ["", "| features | AR_MSPD | AR_MSSD | ADD-S(0.1d) | rot < 5 deg & MSPD < 5 px | median rot err (deg) | s/object median / p90 |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for f in feats:
        m, t = runs[f].summary["metrics"], runs[f].summary["timing"]
        acc.append(f"| {LABELS[f]} | {m['ar_mspd']:.3f} | {m['ar_mssd']:.3f} | {m['recall_adds_0.1d']:.3f} | "
                   f"{m['within_5deg_mspd5px']:.3f} | {m['rot_err_deg_median'] if m['rot_err_deg_median'] is None else round(m['rot_err_deg_median'], 2)} | "
                   f"{t['per_object_s_median']:.3f} / {t['per_object_s_p90']:.3f} |")
    init = runs[feats[0]].summary["init"]  # the starts as the runs drew them
    head = [f"Dataset `{args.dataset}`, refine tier{' (alignment only: one start, no restarts or finishes)' if args.alignment_only else ''}, "
            f"init {init['rot_deg']:g} deg / {init['trans_frac']:g} / {init['depth_frac']:g}, seed 0, "
            f"{'oracle mask' if args.oracle_mask else 'no oracle mask (segmented evidence)'}, "
            f"{runs[feats[0]].summary['n_targets_counted']} targets. RE and RMSE in normalised contour coordinates "
            "(observed contour box = unit square), mean over targets; time = median seconds per object.", ""]
    (args.out / "table_3_1.md").write_text("\n".join(head + lines + acc) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for f in feats:
        traces = [r["error_trace"] for r in runs[f].rows if r.get("error_trace")]
        n = max((len(t) for t in traces), default=0)
        if not n:
            continue
        padded = np.array([t + [t[-1]] * (n - len(t)) for t in traces])  # a converged run stays put
        ax.plot(np.arange(1, n + 1), np.median(padded, axis=0), label=LABELS[f], lw=2)
    ax.set_yscale("log")
    _finish(plt, fig, ax, "LM-ICP iteration", "median contour error (px)", args.out / "fig_3_4.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    for f in feats:
        e = np.sort([r["rot_err_sym_deg"] for r in runs[f].rows if r["visib_fract"] >= 0.1])
        ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=LABELS[f], lw=2)
    ax.axvline(6.0, color="grey", ls="--", lw=1)
    ax.set_xlim(0, 30)
    ax.set_ylim(0, 1)
    _finish(plt, fig, ax, "rotation error after refinement (deg, symmetry-aware)", "share of targets", args.out / "fig_3_5b.png")
    (args.out / "summary.json").write_text(json.dumps({f: runs[f].summary["metrics"] | {"timing": runs[f].summary["timing"]} for f in feats}, indent=2, default=float))
    print(f"wrote {args.out}/table_3_1.md, fig_3_4.png, fig_3_5b.png")


if __name__ == "__main__":
    main()
