import numpy as np
import pytest

from finepose import FineposeError
from conftest import noise_background
from finepose.geometry import Camera, Pose
from finepose.propose import mask_box, mask_iou, propose_regions, slic_superpixels
from finepose.propose.classical import candidate_windows, colour_regions, grabcut_region, object_sides_px


def test_slic_superpixels_cover_the_image():
    img = noise_background(0)
    img[100:200, 300:420] = (250, 20, 20)
    sp = slic_superpixels(img, region_px=16)
    assert sp.labels.shape == img.shape[:2] and sp.labels.min() == 0 and sp.labels.max() == len(sp) - 1
    assert 0.5 * 640 * 480 / 256 < len(sp) < 2 * 640 * 480 / 256
    assert sp.area_px.sum() == 640 * 480
    # Superpixels inside the red square are red and flat.
    inner = np.unique(sp.labels[135:165, 340:380])
    assert np.all(sp.lab_mean[inner, 1] > 170) and np.all(sp.lab_std[inner] < 3)
    assert sp.features.shape == (len(sp), 8)


def test_colour_regions_split_touching_plain_objects():
    # Two discs that touch: a red one shaded from bright to dark (as a lit curved surface is) and
    # a blue one, on a dark background. The red one stays one region despite its shading; the
    # blue one is a region of its own.
    H, W = 240, 320
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full((H, W, 3), 15, np.uint8)
    red = np.hypot(xx - 110, yy - 120) < 60
    blue = np.hypot(xx - 215, yy - 120) < 46
    shade = np.clip(1.1 - (xx - 50) / 150.0, 0.3, 1.0)[..., None]
    img[red] = (shade * np.array([230.0, 60.0, 40.0]))[red].astype(np.uint8)
    img[blue] = (40, 70, 220)
    sp = slic_superpixels(img, region_px=10)
    inside = np.bincount(sp.labels[red | blue], minlength=len(sp)) / sp.area_px
    regions = colour_regions(sp, inside - 0.5, min_area_px=100)
    assert len(regions) == 2
    masks = [np.isin(sp.labels, idx) for idx in regions]
    assert mask_iou(masks[0], red) > 0.85 and mask_iou(masks[1], blue) > 0.85  # largest first
    # Without evidence there are no regions.
    assert colour_regions(sp, np.full(len(sp), -1.0)) == []


def test_candidate_windows_find_a_square_region():
    llr = np.full((240, 320), -4.0)
    llr[60:140, 150:230] = 4.0  # an 80 px object
    wins = candidate_windows(llr, [20, 40, 80, 160], top_n=2)
    box, score = wins[0]
    assert box[2] == 80 and abs(box[0] - 150) <= 4 and abs(box[1] - 60) <= 4
    assert score > wins[1][1]


def test_object_sides_follow_the_camera():
    cam = Camera.from_intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    sides = object_sides_px(cam, 100.0, (300.0, 2000.0))
    assert sides[0] == round(0.55 * 600 * 100 / 2000) and sides[-1] == 200
    assert sides == sorted(sides)


def test_mask_helpers():
    a = np.zeros((10, 10), bool)
    a[2:5, 3:7] = True
    assert mask_box(a) == (3.0, 2.0, 4.0, 3.0)
    assert mask_box(np.zeros((4, 4), bool)) is None
    b = np.zeros_like(a)
    b[2:5, 5:9] = True
    assert mask_iou(a, b) == pytest.approx(6 / 18)


def test_proposals_on_a_rendered_scene(scene, duck_ape_library, lmo_models):
    image, cam, truths, masks = scene
    diam = {k: lmo_models[k].diameter_mm for k in (1, 9)}
    props = propose_regions(image, cam, duck_ape_library, diam)
    assert props and all(p.mask.shape == image.shape[:2] for p in props)
    for k, m in masks.items():
        best = max(props, key=lambda p: mask_iou(p.mask, m))
        assert mask_iou(best.mask, m) > 0.5, k
        assert best.obj_ids[0] == k
    # Deterministic.
    again = propose_regions(image, cam, duck_ape_library, diam)
    assert [p.box for p in again] == [p.box for p in props]
    with pytest.raises(FineposeError, match="diameter"):
        propose_regions(image, cam, duck_ape_library, {1: 100.0})


@pytest.fixture(scope="module")
def plain_scene(box_model, cylinder_model, renderer):
    """A box and a cylinder without colours of their own, the cylinder partly behind the box,
    painted two plain colours (as ``finepose synth`` paints colourless meshes) over a dark, mildly
    noisy floor; and a library of the two."""
    from finepose.coarse import build_library

    cam = Camera.from_intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    poses = [Pose.from_rotvec([0.5, 0.4, 0.1], [-45.0, 0.0, 600.0]), Pose.from_rotvec([1.2, 0.0, 0.0], [15.0, 5.0, 620.0])]
    res = renderer.render(cam, [(box_model, poses[0]), (cylinder_model, poses[1])], rgb=True,
                          colors=[(0.85, 0.3, 0.15), (0.2, 0.45, 0.85)])
    rng = np.random.default_rng(3)
    image = np.clip(rng.normal(30.0, 6.0, (480, 640, 3)), 0, 255).astype(np.uint8)
    image[res.mask > 0] = res.rgb[res.mask > 0]
    masks = {1: res.mask == 1, 2: res.mask == 2}
    library = build_library({1: box_model, 2: cylinder_model}, renderer, views="ico2")
    return image, cam, masks, library


def test_plain_objects_that_touch_get_a_proposal_each(plain_scene, box_model, cylinder_model):
    import cv2

    image, cam, masks, library = plain_scene
    assert not library.colors  # both plain: one shared evidence map
    near = [cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0 for m in masks.values()]
    assert (near[0] & near[1]).any()  # they touch: one blob in the shared evidence map
    props = propose_regions(image, cam, library, {1: box_model.diameter_mm, 2: cylinder_model.diameter_mm})
    for k, m in masks.items():
        best = max(props, key=lambda p: mask_iou(p.mask, m))
        assert mask_iou(best.mask, m) > 0.8, k  # without colour_regions the cylinder's best is 0.34
        assert set(best.obj_ids) == {1, 2}  # shape, not this evidence, tells plain objects apart


def test_per_plain_object_counts_the_windows_of_objects_without_colours(plain_scene, box_model, cylinder_model,
                                                                         scene, duck_ape_library, lmo_models):
    image, cam, masks, library = plain_scene
    diam = {1: box_model.diameter_mm, 2: cylinder_model.diameter_mm}
    boxes = lambda props: [p.box for p in props]  # noqa: E731
    one = propose_regions(image, cam, library, diam, per_object=1)
    assert boxes(propose_regions(image, cam, library, diam, per_object=4, per_plain_object=1)) == boxes(one)
    assert boxes(propose_regions(image, cam, library, diam, per_object=1, per_plain_object=4)) == \
        boxes(propose_regions(image, cam, library, diam, per_object=4))
    # Objects with colours take per_object windows whatever per_plain_object says.
    image, cam, _, _ = scene
    diam = {k: lmo_models[k].diameter_mm for k in (1, 9)}
    few, more = (propose_regions(image, cam, duck_ape_library, diam, per_object=n, per_plain_object=1) for n in (1, 4))
    assert boxes(few) == boxes(propose_regions(image, cam, duck_ape_library, diam, per_object=1, per_plain_object=4))
    assert len(more) > len(few)


def test_grabcut_region_cuts_the_object(scene):
    image, cam, truths, masks = scene
    m = masks[9]
    ys, xs = np.nonzero(m)
    box = (xs.min() - 5.0, ys.min() - 5.0, np.ptp(xs) + 11.0, np.ptp(ys) + 11.0)
    prior = np.where(m, 1.0, -1.0)
    prior[ys.min():ys.min() + 10] = 1.0  # a wrong stripe in the prior: GrabCut's colour models fix it
    cut = grabcut_region(image, box, prior)
    assert mask_iou(cut, m) > 0.85
