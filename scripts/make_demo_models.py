"""Regenerate the demo's models (src/finepose/demo_data/lmo/models/) from the LM-O release.

The BOP ``models_eval`` meshes (a few thousand vertices each, light enough to ship) carry no
colours; the full ``models`` do. Every ``models_eval`` vertex takes the colour of the nearest full-
model vertex, and the result is written as binary PLY with normals and vertex colours, with the
release's ``models_info.json``. Usage: python scripts/make_demo_models.py ../shared/data/lmo
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from scipy.spatial import cKDTree

from finepose.models import load_models
from finepose.models.loading import save_bop_models


def main(lmo: Path, out: Path) -> None:
    full = load_models(lmo / "models")
    light = load_models(lmo / "models_eval")
    for k, m in light.items():
        f = full[k]
        _, idx = cKDTree(f.vertices).query(m.vertices)
        m.vertex_colors = f.vertex_colors[idx]
    save_bop_models(light, out)
    shutil.copy(lmo / "models_eval" / "models_info.json", out / "models_info.json")  # the release's, unchanged


if __name__ == "__main__":
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/lmo")
    main(root, Path(__file__).resolve().parents[1] / "src" / "finepose" / "demo_data" / "lmo" / "models")
