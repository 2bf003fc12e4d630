import filecmp
import json

import numpy as np
import pytest

from finepose import FineposeError
from finepose.data.bop import BopDataset
from finepose.data.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def small_models(lmo_models):
    return {k: lmo_models[k] for k in (1, 5, 9, 12)}


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory, small_models, renderer):
    out = tmp_path_factory.mktemp("synth") / "ds"
    generate(small_models, out, SynthConfig(scenes=2, images_per_scene=3, objects=(3, 4), seed=7), renderer)
    return out


def test_writes_a_complete_bop_dataset(synth_root, small_models):
    ds = BopDataset(synth_root)
    assert ds.scene_ids() == [1, 2]
    assert sorted(ds.load_models()) == sorted(small_models)
    info = json.loads((synth_root / "models" / "models_info.json").read_text())
    assert info["1"]["diameter"] == pytest.approx(small_models[1].diameter_mm)
    cam = json.loads((synth_root / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (640, 480)
    n = 0
    for im in ds.images():
        assert im.read_rgb().shape == (480, 640, 3)
        depth = im.read_depth()
        assert depth.max() > 0
        sc = json.loads((im.scene_dir / "scene_camera.json").read_text())[str(im.im_id)]
        assert "cam_R_w2c" in sc
        for g in im.gt:
            n += 1
            assert 300 < g.pose.t[2] < 2500  # objects at tabletop distances
    assert n >= 2 * 3 * 3


def test_masks_agree_with_rerendered_ground_truth(synth_root, small_models, renderer):
    ds = BopDataset(synth_root)
    occluded = 0
    for im in ds.images():
        for g in im.gt:
            alone = renderer.render_mask(im.camera, small_models[g.obj_id], g.pose)
            full = im.read_mask(g.gt_id, visible=False)
            visib = im.read_mask(g.gt_id)
            np.testing.assert_array_equal(full, alone)
            assert np.all(visib <= full)
            # visib_fract is the visible share of the whole silhouette.
            assert g.info["px_count_visib"] == visib.sum()
            assert g.visib_fract == pytest.approx(visib.sum() / g.info["px_count_all"])
            # The depth image shows this object wherever it is visible.
            d = im.read_depth()
            own = renderer.render_depth(im.camera, small_models[g.obj_id], g.pose)
            assert np.all(np.abs(d[visib] - own[visib]) <= 15.0 + 0.1)
            occluded += g.visib_fract < 0.95
    assert occluded >= 1


def test_same_seed_same_dataset(tmp_path, small_models, renderer, synth_root):
    again = tmp_path / "again"
    generate(small_models, again, SynthConfig(scenes=2, images_per_scene=3, objects=(3, 4), seed=7), renderer)
    cmp = filecmp.dircmp(synth_root, again)

    def same(c):
        assert not c.left_only and not c.right_only and not c.diff_files, (c.left, c.diff_files)
        _, mismatch, errors = filecmp.cmpfiles(c.left, c.right, c.common_files, shallow=False)
        assert not mismatch and not errors, mismatch
        for sub in c.subdirs.values():
            same(sub)

    same(cmp)
    other = tmp_path / "other"
    generate(small_models, other, SynthConfig(scenes=1, images_per_scene=1, objects=(3, 4), seed=8), renderer)
    assert (other / "test/000001/rgb/000000.png").read_bytes() != (synth_root / "test/000001/rgb/000000.png").read_bytes()


def test_bad_config():
    with pytest.raises(FineposeError, match="--objects"):
        SynthConfig(objects=(4, 2))
    with pytest.raises(FineposeError, match="at least 1"):
        SynthConfig(scenes=0)


def _tallest_world_point_mm(root) -> float:
    """The highest scene point above the table (world z, mm) seen in any image of a dataset."""
    from finepose.geometry import Pose
    from finepose.geometry.projection import backproject

    top = -np.inf
    for im in BopDataset(root).images():
        sc = json.loads((im.scene_dir / "scene_camera.json").read_text())[str(im.im_id)]
        world_to_cam = Pose(np.array(sc["cam_R_w2c"]).reshape(3, 3), np.array(sc["cam_t_w2c"]))
        d = im.read_depth()
        v, u = np.nonzero(d > 0)
        cam = backproject(np.column_stack([u + 0.5, v + 0.5]), d[v, u], im.camera.K)
        top = max(top, float(world_to_cam.inverse().apply(cam)[:, 2].max()))
    return top


def test_distractor_models_stand_in_for_the_shapes_unannotated(tmp_path, small_models, renderer, synth_root):
    import trimesh

    from conftest import model_from_trimesh

    # A 160 mm cube: in any resting pose taller than these annotated objects and the shapes (at most 110 mm).
    cube = model_from_trimesh(trimesh.creation.box(extents=(160.0, 160.0, 160.0)), obj_id=99, name="cube")
    cfg = SynthConfig(scenes=1, images_per_scene=3, objects=(3, 4), distractors=(6, 6), seed=7)
    out = generate(small_models, tmp_path / "clutter", cfg, renderer, distractor_models=[cube])
    assert _tallest_world_point_mm(out) > 140.0
    assert _tallest_world_point_mm(synth_root) < 140.0
    ds = BopDataset(out)
    assert sorted(ds.load_models()) == sorted(small_models)  # the cube is not one of the dataset's models
    assert all(g.obj_id in small_models for im in ds.images() for g in im.gt)
    tiny = model_from_trimesh(trimesh.creation.box(extents=(0.2, 0.2, 0.2)), obj_id=98, name="metres")
    with pytest.raises(FineposeError, match="distractor model metres: 0.346 mm across; wrong --distractor-scale"):
        generate(small_models, tmp_path / "tiny", cfg, renderer, distractor_models=[tiny])
    assert not (tmp_path / "tiny").exists()
    with pytest.raises(FineposeError, match="is the same mesh as one of the annotated models"):
        generate(small_models, tmp_path / "same", cfg, renderer, distractor_models=[small_models[1]])
