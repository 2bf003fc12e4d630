"""Per-object table of a ``finepose eval --tier full`` run (like the thesis's Table 3.2): targets,
share found (an estimate of the object matched to it), AR_MSPD, AR_MSSD, share within 6 deg, median
rotation and translation error of the found ones.

Usage: .venv/bin/python benchmarks/full_tier_table.py EVAL_OUT_DIR [NAMES_JSON]
(NAMES_JSON: optional {"obj_id": "name"} for the first column.)
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np


def main() -> None:
    out = Path(sys.argv[1])
    names = json.loads(Path(sys.argv[2]).read_text()) if len(sys.argv) > 2 else {}
    summary = json.loads((out / "summary.json").read_text())
    with (out / "per_target.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if float(r["visib_fract"]) >= 0.1]
    lines = ["| object | targets | found | AR_MSPD | AR_MSSD | within 6 deg | median rot. err. (found) | median trans. err. mm (found) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for obj, block in summary["per_object"].items():
        sub = [r for r in rows if r["obj_id"] == obj]
        found = [r for r in sub if r["est_obj_id"] == obj]
        med = (lambda k: f"{np.median([float(r[k]) for r in found]):.1f}" if found else "–")
        lines.append(f"| {obj} {names.get(obj, '')} | {block['n_targets']} | {len(found) / max(len(sub), 1):.2f} | "
                     f"{block['ar_mspd']:.3f} | {block['ar_mssd']:.3f} | {block['within_6deg']:.2f} | {med('rot_err_sym_deg')} | "
                     f"{med('trans_err_mm')} |")
    m = summary["metrics"]
    lines.append(f"| all | {summary['n_targets_counted']} | {m['detection_recall']:.2f} | {m['ar_mspd']:.3f} | {m['ar_mssd']:.3f} | "
                 f"{m['within_6deg']:.2f} | | |")
    print("\n".join(lines))
    print(f"\ndetection precision {m['detection_precision']:.3f}, recall {m['detection_recall']:.3f}, identification "
          f"{m['classification_accuracy']:.3f}, coarse within 20 deg {m['coarse_within_20deg']:.3f}; per image "
          f"{summary['timing']['per_image_s_median']:.2f} s median ({summary['timing']['workers']} worker(s), "
          f"{summary['options'].get('processes', 1)} process(es) per image)")


if __name__ == "__main__":
    main()
