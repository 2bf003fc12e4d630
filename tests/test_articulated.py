import numpy as np
import pytest

from finepose import FineposeError
from finepose.demo import demo_data_dir
from finepose.evaluate import metrics as M
from finepose.geometry import Pose, Viewpoint, viewpoint_to_pose
from finepose.models.articulated import load_urdf

ROOT = demo_data_dir().parent / "articulated"


@pytest.fixture(scope="module")
def objects():
    return {n: load_urdf(ROOT / n / f"{n}.urdf") for n in ("scissors", "laptop", "ruler")}


def test_shipped_objects_load(objects):
    s, lap, ru = objects["scissors"], objects["laptop"], objects["ruler"]
    assert s.joint_names == ["pivot"] and s.links == ["blade_a", "blade_b"]
    assert ru.joint_names == ["fold1", "fold2"] and len(ru.links) == 3
    assert lap.joints[0].lower == 0.0 and lap.joints[0].upper == pytest.approx(np.radians(120), abs=1e-3)
    for m in objects.values():
        assert m.posed(m.default_q()).has_color and 100 < m.diameter_mm < 500


def test_forward_kinematics(objects):
    lap = objects["laptop"]
    closed = lap.posed({"hinge": 0.0}).vertices
    assert closed[:, 2].max() == pytest.approx(18 + 8, abs=1.5)  # the lid lies on the base (mm)
    opened = lap.posed({"hinge": np.pi / 2}).vertices
    assert opened[:, 2].max() == pytest.approx(18 + 210, abs=2.0)  # the lid stands up: its depth is 210 mm
    ru = objects["ruler"]
    T = ru.link_transforms({"fold1": np.pi / 2, "fold2": 0.0})
    np.testing.assert_allclose(T["seg3"][:3, 3], [120.0, 120.0, 0.0], atol=1e-6)  # turned up at the first fold
    with pytest.raises(FineposeError, match="no joint"):
        ru.link_transforms({"elbow": 1.0})


URDF = """<?xml version="1.0"?>
<robot name="bad">
  <link name="a"><visual><geometry><mesh filename="{mesh_a}"/></geometry></visual></link>
  <link name="b"><visual><geometry><mesh filename="{mesh_b}"/></geometry></visual></link>
  <joint name="j" type="{jtype}"><parent link="{parent}"/><child link="b"/><axis xyz="0 0 1"/>{limit}</joint>
  {extra}
</robot>
"""


def _write(tmp_path, **kw):
    import shutil

    shutil.copy(ROOT / "scissors" / "blade_a.ply", tmp_path / "blade.ply")
    args = dict(mesh_a="blade.ply", mesh_b="blade.ply", jtype="revolute", parent="a",
                limit='<limit lower="0" upper="1" effort="1" velocity="1"/>', extra="")
    args.update(kw)
    p = tmp_path / "x.urdf"
    p.write_text(URDF.format(**args))
    return p


def test_bad_urdfs(tmp_path):
    assert load_urdf(_write(tmp_path)).joint_names == ["j"]
    with pytest.raises(FineposeError, match=r"x\.urdf: link 'b': mesh file 'none\.ply' not found"):
        load_urdf(_write(tmp_path, mesh_b="none.ply"))
    with pytest.raises(FineposeError, match=r"joint 'j' \(revolute\) has no <limit"):
        load_urdf(_write(tmp_path, limit=""))
    with pytest.raises(FineposeError, match="joint 'j' has type 'floating'"):
        load_urdf(_write(tmp_path, jtype="floating"))
    cyc = '<joint name="k" type="fixed"><parent link="b"/><child link="a"/></joint>'
    with pytest.raises(FineposeError, match="cycle"):
        load_urdf(_write(tmp_path, extra=cyc))
    with pytest.raises(FineposeError, match="names link 'c'"):
        load_urdf(_write(tmp_path, parent="c"))
    with pytest.raises(FineposeError, match="no such URDF"):
        load_urdf(tmp_path / "none.urdf")


def test_fixed_joints_fold_into_the_parent(tmp_path):
    fixed = ('<link name="c"><visual><geometry><mesh filename="blade.ply"/></geometry></visual></link>'
             '<joint name="f" type="fixed"><parent link="b"/><child link="c"/><origin xyz="0.1 0 0" rpy="0 0 0"/></joint>')
    m = load_urdf(_write(tmp_path, extra=fixed))
    assert m.links == ["a", "b"] and m.joint_names == ["j"]
    assert len(m.link_models["b"].vertices) == 2 * len(m.link_models["a"].vertices)


def test_articulated_refinement_recovers_pose_and_joint(objects, renderer, camera):
    from finepose.evaluate.bench import perturb_pose
    from finepose.fine import refine
    from finepose.fine.articulated import render_articulated

    m = objects["scissors"]
    q = {"pivot": 0.45}
    truth = viewpoint_to_pose(Viewpoint(30.0, 60.0, 10.0, 600.0), ray=camera.pixel_rays([[330.0, 230.0]])[0])
    res, names = render_articulated(renderer, camera, m, truth, q, rgb=True)
    assert names == m.links and set(np.unique(res.mask)) == {0, 1, 2}
    init = perturb_pose(truth, m.diameter_at(q), np.random.default_rng(1), 15.0, 0.1, 0.05)
    est = refine(res.rgb, camera, m, init, mask=res.mask > 0, init_joints={"pivot": 0.45 - np.radians(20)})
    assert est.ok and abs(np.degrees(est.extra["joints"]["pivot"] - 0.45)) < 3.0
    assert M.rotation_error_deg(est.pose.R, truth.R) < 5.0
    assert est.score > 0.9 and est.error_trace
    # Rigid only: the joint stays where it started, and the fit is worse.
    from finepose.fine.articulated import refine_articulated

    rigid = refine_articulated(res.rgb, camera, m, init, {"pivot": 0.45 - np.radians(20)}, mask=res.mask > 0, joints=False)
    assert rigid.extra["joints"]["pivot"] == pytest.approx(0.45 - np.radians(20)) and rigid.score < est.score
    # The joint trust region: one round (no restarts, no second segmentation) moves the pivot
    # towards the truth by at most joint_step_deg; without it, further.
    one = dict(mask=res.mask > 0, rounds=1, restart_below=0.0, segment_rounds=1)
    q_start = 0.45 - np.radians(20)
    step = refine_articulated(res.rgb, camera, m, truth, {"pivot": q_start}, joint_step_deg=0.5, **one)
    assert 0.1 < np.degrees(step.extra["joints"]["pivot"] - q_start) <= 0.5 + 1e-6
    free = refine_articulated(res.rgb, camera, m, truth, {"pivot": q_start}, joint_step_deg=None, **one)
    assert np.degrees(free.extra["joints"]["pivot"] - q_start) > 1.0
    bad = refine(res.rgb, camera, m, Pose(np.eye(3), np.array([0.0, 0.0, -100.0])), mask=res.mask > 0)
    assert not bad.ok and "behind the camera" in bad.failed


def test_synth_and_eval_with_articulated_objects(tmp_path, objects, renderer):
    import json

    from finepose.data.bop import BopDataset
    from finepose.data.synth import SynthConfig, generate
    from finepose.evaluate.bench import EvalConfig, run_eval
    from finepose.models import load_models

    ms = load_models(ROOT)  # the folder of URDF sub-folders: ids 1..3 in name order
    assert [m.name for m in ms.values()] == ["laptop", "ruler", "scissors"]
    root = generate({1: ms[1], 3: ms[3]}, tmp_path / "syn", SynthConfig(scenes=1, images_per_scene=2, objects=(2, 2), seed=3), renderer)
    ds = BopDataset(root)
    loaded = ds.load_models()
    assert loaded[3].joint_names == ["pivot"]  # the URDF was copied into models/ and listed in models_info
    gts = json.loads((root / "test" / "000001" / "scene_gt.json").read_text())["0"]
    for g in gts:
        m = loaded[g["obj_id"]]
        q = g["joints"]
        assert set(q) == set(m.joint_names) and all(j.lower <= q[j.name] <= j.upper for j in m.joints)
    out = run_eval(EvalConfig(dataset=str(root), estimator="fine", oracle_mask=True))
    rows = out.rows
    assert rows and all("joint_err_max" in r and r["est_joints"] is not None for r in rows if r["failed"] is None)
    m = out.summary["metrics"]
    assert m["joint_err_median"] is not None and 0.0 <= m["within_5deg_joint3_mspd5px"] <= 1.0
    # The initial joint values were 20 deg off; the refinement brings them closer.
    assert m["joint_err_median"] < 20.0
    rigid = run_eval(EvalConfig(dataset=str(root), estimator="fine", oracle_mask=True, options={"articulate": False}))
    assert rigid.summary["metrics"]["joint_err_median"] == pytest.approx(20.0, abs=0.5)


def test_refine_command_with_a_urdf(tmp_path, objects, renderer, camera):
    import json
    import subprocess
    import sys

    from finepose.data.io import write_image
    from finepose.fine.articulated import render_articulated

    m = objects["laptop"]
    truth = viewpoint_to_pose(Viewpoint(200.0, 40.0, 0.0, 900.0), ray=camera.pixel_rays([[320.0, 240.0]])[0])
    res, _ = render_articulated(renderer, camera, m, truth, {"hinge": 1.2}, rgb=True)
    write_image(tmp_path / "img.png", res.rgb)
    write_image(tmp_path / "mask.png", res.mask > 0)
    (tmp_path / "cam.json").write_text(json.dumps(camera.to_dict()))
    (tmp_path / "pose.json").write_text(json.dumps(truth.to_dict()))
    r = subprocess.run([sys.executable, "-m", "finepose.cli", "refine", str(tmp_path / "img.png"), "--camera", str(tmp_path / "cam.json"),
                        "--model", str(ROOT / "laptop" / "laptop.urdf"), "--pose", str(tmp_path / "pose.json"), "--mask",
                        str(tmp_path / "mask.png"), "--joints", "hinge=0.9", "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "out" / "pose.json").read_text())
    assert abs(out["joints"]["hinge"] - 1.2) < np.radians(3) and (tmp_path / "out" / "overlay.png").is_file()
