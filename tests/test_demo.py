import json
import os
import subprocess
import sys

import numpy as np

from finepose.demo import demo_data_dir, run_demo, run_refine_demo


def test_demo_data_ships_with_attribution():
    d = demo_data_dir()
    assert (d / "ATTRIBUTION.md").read_text().count("CC BY-SA 4.0") == 1
    scene = json.loads((d / "scene.json").read_text())
    assert len(scene["gt"]) == 8 and len(list((d / "models").glob("obj_*.ply"))) == 8


def test_demo_finds_the_objects(tmp_path, monkeypatch):
    """The main job: library built (then cached), the objects found from the images alone."""
    monkeypatch.setenv("FINEPOSE_CACHE", str(tmp_path / "cache"))
    report = run_demo(tmp_path / "demo")
    assert not report.library_cached and list((tmp_path / "cache").glob("demo-lmo-*.npz"))
    real, syn = report.scenes
    assert len(real.rows) == 8 and len(syn.rows) == 5
    # The synthetic scene is found well; the real image is hard for colour proposals (see README).
    good = [r for r in syn.rows if r.found and r.rot_deg < 10 and r.trans_mm < 20]
    assert len(good) >= 3
    # What is reported is mostly right (the egg box, 30% hidden behind the driller, is fitted in
    # front of it, 23 deg off: the visible part fitted as if whole, see README).
    assert sum(r.rot_deg >= 15 for r in syn.rows if r.found) <= 1
    for name in ("real.png", "synthetic.png", "real_truth.png", "synthetic_truth.png", "results.json"):
        assert (tmp_path / "demo" / name).is_file()
    # The command: the cached library, tables on stdout.
    env = {**os.environ, "FINEPOSE_CACHE": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "demo", "--out", str(tmp_path / "d")], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "loaded from the cache" in r.stdout and "duck" in r.stdout and "synthetic image" in r.stdout


def test_refine_demo(tmp_path):
    rows = run_refine_demo(tmp_path / "demo", features="none")
    assert len(rows) == 8
    start = np.median([r.init_trans_mm for r in rows])
    final = np.median([r.trans_mm for r in rows])
    assert final < start  # the refinement brings the objects closer to their true positions
    assert all(np.isfinite(r.rot_deg) and r.time_s > 0 for r in rows)
    for name in ("start.png", "refined.png", "results.json"):
        assert (tmp_path / "demo" / name).is_file()
