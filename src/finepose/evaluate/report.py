"""What ``finepose eval`` writes: BOP results CSV, per-target CSV, summary JSON and an HTML report
with error CDFs, a per-object table and overlays of estimates on their images."""

from __future__ import annotations

import csv
import html
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from finepose.data.bop import BopDataset, format_results_csv
from finepose.data.io import atomic_path, json_safe, write_image

PER_TARGET_COLUMNS = [
    "scene_id", "im_id", "obj_id", "gt_id", "visib_fract", "est_obj_id", "score", "failed",
    "rot_err_deg", "rot_err_sym_deg", "trans_err_mm", "add_mm", "adds_mm", "mssd_mm", "mspd_px", "vsd_mean",
    "viewpoint_mpe", "azimuth_err_deg", "elevation_err_deg", "coarse_rot_err_deg", "re", "rmse", "iterations",
    "time_s", "diameter_mm", "est_R", "est_t", "gt_R", "gt_t", "joint_err_max", "joint_err", "est_joints", "gt_joints",
]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, dict):  # joint values / errors of articulated objects, by joint name
        return json.dumps({k: round(float(x), 6) for k, x in v.items()})
    if isinstance(v, (list, tuple)):
        return " ".join(f"{float(x):.8g}" for x in v)
    if isinstance(v, float):
        return "inf" if v == math.inf else ("nan" if math.isnan(v) else f"{v:.6g}")
    return str(v)


def per_target_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(PER_TARGET_COLUMNS)
    for r in rows:
        r = dict(r)
        r["vsd_mean"] = float(np.mean(r["vsd"])) if r.get("vsd") is not None else None
        w.writerow([_cell(r.get(c)) for c in PER_TARGET_COLUMNS])
    return buf.getvalue()


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _cdf_plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("rot_err_sym_deg", "rotation error (deg, symmetry-aware)", 45.0),
        ("trans_err_mm", "translation error (mm)", 100.0),
        ("mssd_rel", "MSSD / diameter", 0.5),
        ("mspd_px", "MSPD (px)", 50.0),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for ax, (key, label, xmax) in zip(axes, panels):
        if key == "mssd_rel":
            v = np.array([r["mssd_mm"] / r["diameter_mm"] for r in rows])
        else:
            v = np.array([r[key] for r in rows], dtype=float)
        v = np.sort(v)
        ax.plot(v, np.arange(1, len(v) + 1) / max(len(v), 1), lw=2)
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 1)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of targets")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())


def _overlays(outcome, out_dir: Path, n: int = 6) -> list[tuple[str, str]]:
    """Estimated (shaded, red outline) and true (green outline) poses drawn on a few images, picked
    across the range of MSPD errors. Returns (file name, caption) pairs."""
    from finepose.models.loading import load_models
    from finepose.render.renderer import default_renderer

    rows = sorted((r for r in outcome.rows if r["est_R"] is not None), key=lambda r: r["mspd_px"])
    if not rows:
        return []
    picks = [rows[int(round(q * (len(rows) - 1)))] for q in np.linspace(0, 1, min(n, len(rows)))]
    ds = BopDataset(outcome.config.dataset, outcome.config.split)
    models = load_models(ds.models_dir, obj_ids=sorted({r["obj_id"] for r in picks}))
    renderer = default_renderer()
    with atomic_path(out_dir / "overlays") as folder:  # replaces any overlays of an earlier run
        folder.mkdir()
        return [_one_overlay(ds.image(r["scene_id"], r["im_id"]), models[r["obj_id"]], renderer, r, folder) for r in picks]


def _one_overlay(im, model, renderer, r: dict[str, Any], folder: Path) -> tuple[str, str]:
    import cv2

    from finepose.geometry.pose import Pose
    from finepose.render.overlay import draw_overlay

    est = Pose(np.reshape(r["est_R"], (3, 3)), r["est_t"])
    gt = Pose(np.reshape(r["gt_R"], (3, 3)), r["gt_t"])
    m_est = m_gt = model
    if r.get("est_joints") is not None:  # articulated: posed at the estimated and the true joint values
        m_est, m_gt = model.posed(r["est_joints"]), model.posed(r["gt_joints"])
    pic = draw_overlay(renderer, im.camera, im.read_rgb(), [(m_est, est)], colors=[(230, 25, 75)])
    gt_mask = renderer.render_mask(im.camera, m_gt, gt).astype(np.uint8)
    contours, _ = cv2.findContours(gt_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(pic, contours, -1, (60, 220, 75), 1, lineType=cv2.LINE_AA)
    name = f"s{r['scene_id']:06d}_i{r['im_id']:06d}_g{r['gt_id']:03d}.png"
    write_image(folder / name, pic)
    return (f"overlays/{name}", f"scene {r['scene_id']} image {r['im_id']} object {r['obj_id']}: "
            f"rotation {r['rot_err_sym_deg']:.1f} deg, MSPD {r['mspd_px']:.1f} px")


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3f}"
    return html.escape(str(v))


def write_outputs(outcome, out_dir: str | Path, overlays: int = 6) -> Path:
    """Write results.csv, per_target.csv, summary.json, cdf.png, overlays/ and report.html."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_text(out_dir / "results.csv", format_results_csv(outcome.results))
    _write_text(out_dir / "per_target.csv", per_target_csv(outcome.rows))
    summary = json_safe(outcome.summary)
    _write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    counted = [r for r in outcome.rows if r["visib_fract"] >= 0.1]
    _cdf_plot(counted or outcome.rows, out_dir / "cdf.png")
    pics = _overlays(outcome, out_dir, overlays) if overlays else []

    s = summary
    m = s["metrics"]
    metric_rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{_fmt(v)}</td></tr>" for k, v in m.items())
    timing_rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{_fmt(v)}</td></tr>" for k, v in s["timing"].items())
    cols = ["n_targets", "ar_mssd", "ar_mspd", "recall_adds_0.1d", "rot_err_deg_median", "trans_err_mm_median", "within_6deg", "time_s_median"]
    obj_rows = "".join(
        "<tr><td>" + html.escape(k) + "</td>" + "".join(f"<td>{_fmt(v.get(c))}</td>" for c in cols) + "</tr>"
        for k, v in s["per_object"].items()
    )
    fails = "".join(f"<li>scene {f['scene_id']} image {f['im_id']}: {html.escape(str(f['error']))}</li>" for f in s.get("failures", []))
    figs = "".join(f'<figure><img src="{n}" width="480"><figcaption>{html.escape(c)}</figcaption></figure>' for n, c in pics)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>finepose eval: {html.escape(s['estimator'])} / {html.escape(s['tier'])}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}} table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} td:first-child{{text-align:left}}
figure{{display:inline-block;margin:4px}} figcaption{{font-size:12px}}</style></head><body>
<h1>finepose eval</h1>
<p>estimator <b>{html.escape(s['estimator'])}</b>, tier <b>{html.escape(s['tier'])}</b>, dataset {html.escape(s['dataset'])}
(split {html.escape(s['split'])}): {s['n_images']} images, {s['n_targets']} targets ({s['n_targets_counted']} at least 10% visible count
in the metrics); targets: {html.escape(str(s['targets']))}; init {html.escape(json.dumps(s['init']))}; oracle mask {s['oracle_mask']}; oracle table {s.get('oracle_table', False)}; seed {s['seed']}.</p>
<h2>Metrics</h2><table>{metric_rows}</table>
<h2>Error distributions</h2><img src="cdf.png" width="1400">
<h2>Per object</h2><table><tr><th>obj</th>{''.join(f'<th>{c}</th>' for c in cols)}</tr>{obj_rows}</table>
<h2>Timing</h2><table>{timing_rows}</table>
{'<h2>Failed images</h2><ul>' + fails + '</ul>' if fails else ''}
<h2>Overlays</h2><p>estimate shaded with a red outline, truth outlined in green; picked across the range of MSPD.</p>{figs}
</body></html>
"""
    _write_text(out_dir / "report.html", page)
    return out_dir
