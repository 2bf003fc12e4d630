import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from finepose.models.symmetry_detect import detect_symmetries
from finepose.models import save_bop_models
from tests.conftest import model_from_trimesh


def test_cylinder_has_a_continuous_axis_and_a_flip(cylinder_model):
    rep = detect_symmetries(cylinder_model)
    assert len(rep.continuous) == 1
    axis = np.abs(rep.continuous[0]["axis"])
    assert axis[2] == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(rep.continuous[0]["offset"], 0, atol=1.0)
    assert len(rep.discrete) == 1  # top-bottom flip: one generator beside the axis


def test_box_has_three_flips_and_asymmetric_shape_none(box_model):
    rep = detect_symmetries(box_model)
    assert not rep.continuous
    assert len(rep.discrete) == 3
    for T in rep.discrete:
        R = T[:3, :3]
        assert np.trace(R) == pytest.approx(-1.0, abs=1e-3)  # half turns
    # An L-shaped part has no symmetry.
    a = trimesh.creation.box(extents=(80, 20, 20))
    b = trimesh.creation.box(extents=(20, 60, 20))
    b.apply_translation((30, 30, 0))
    c = trimesh.creation.box(extents=(20, 20, 50))
    c.apply_translation((-30, 0, 25))
    lshape = model_from_trimesh(trimesh.util.concatenate([a, b, c]), name="L")
    rep = detect_symmetries(lshape)
    assert not rep.continuous and not rep.discrete


def test_lmo_eggbox_and_glue_match_bop(lmo_models):
    from finepose.evaluate.metrics import rotation_error_deg

    for obj_id in (10, 11):
        m = lmo_models[obj_id]
        rep = detect_symmetries(m)
        assert len(rep.discrete) == 1 and not rep.continuous
        bop = m.symmetries_discrete[0]
        # Same half turn as the dataset's annotation (to a few degrees).
        assert rotation_error_deg(rep.discrete[0][:3, :3], bop[:3, :3]) < 5.0
    for obj_id in (1, 6, 8):
        rep = detect_symmetries(lmo_models[obj_id])
        assert not rep.discrete and not rep.continuous


def test_symmetries_command_updates_models_info(tmp_path, cylinder_model, box_model):
    save_bop_models({1: cylinder_model, 2: box_model}, tmp_path / "models")
    info0 = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert "symmetries_continuous" in info0["1"]
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "models", "symmetries", str(tmp_path / "models")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert len(info["1"]["symmetries_continuous"]) == 1 and len(info["2"]["symmetries_discrete"]) == 3
    assert info["2"]["diameter"] == pytest.approx(info0["2"]["diameter"])
    from finepose.models import load_models

    ms = load_models(tmp_path / "models")
    assert len(ms[2].symmetry_transforms()[0]) == 4
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "models", "symmetries", str(tmp_path / "nothing")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--out" in r.stderr


@pytest.mark.parametrize("detect", [True, False])
def test_synth_writes_the_detected_symmetries_of_bare_meshes(tmp_path, box_model, detect):
    # A folder of meshes has no models_info.json: the synthetic dataset's carries the box's half
    # turns, so that its evaluation does not count a turned box as wrong.
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.Trimesh(box_model.vertices, box_model.faces, process=False).export(meshes / "box.ply")
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "synth", "--models", str(meshes), "--out", str(out),
                        "--scenes", "1", "--images-per-scene", "1", "--objects", "1-1", "--distractors", "0-0",
                        "--width", "160", "--height", "120"] + ([] if detect else ["--no-detect-symmetries"]),
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert len(info["1"].get("symmetries_discrete", [])) == (3 if detect else 0)
