import numpy as np
import pytest

from finepose import FineposeError
from finepose.geometry import Pose, Viewpoint, viewpoint_to_pose
from finepose.render import mask_contour, model_contour, occluding_edges
from finepose.render.contour import signed_area


def _boundary_distance(mask: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (px) from points to the centres of the mask's boundary pixels."""
    import cv2
    from scipy.spatial import cKDTree

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    b = np.vstack([c.reshape(-1, 2) for c in contours]) + 0.5
    return cKDTree(b).query(points)[0]


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point (N, 2) to the nearest segment a[k]-b[k]."""
    ab = b - a
    out = np.full(len(points), np.inf)
    for i in range(0, len(points), 64):
        p = points[i:i + 64, None, :]
        t = np.clip(np.einsum("nkd,kd->nk", p - a[None], ab) / np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-12), 0, 1)
        closest = a[None] + t[..., None] * ab[None]
        out[i:i + 64] = np.linalg.norm(p - closest, axis=2).min(axis=1)
    return out


POSES = [Viewpoint(30, 20, 0, 600), Viewpoint(200, 45, 30, 900), Viewpoint(300, -10, -60, 450)]


@pytest.mark.parametrize("vp", POSES)
@pytest.mark.parametrize("name", ["lmo1", "lmo8", "lmo12", "box", "cylinder"])
def test_model_contour_3d_points_reproject_onto_rendered_contour(request, renderer, camera, lmo_models, vp, name):
    model = {"box": request.getfixturevalue("box_model"), "cylinder": request.getfixturevalue("cylinder_model")}.get(name)
    if model is None:
        model = lmo_models[int(name[3:])]
    pose = viewpoint_to_pose(vp, ray=camera.pixel_rays([[280.0, 260.0]])[0])
    c = model_contour(renderer, camera, model, pose, n_points=300)
    assert c.points.shape == (300, 2) and c.points_3d.shape == (300, 3) and c.tangents.shape == (300,)
    # Reproject the model-frame points and compare with an independent full-image render.
    reproj = camera.project(pose.apply(c.points_3d))
    full = renderer.render_mask(camera, model, pose)
    assert _boundary_distance(full, reproj).max() <= 1.0
    # The 3D points lie on the model surface.
    import trimesh

    from scipy.spatial import cKDTree

    surface = trimesh.Trimesh(model.vertices, model.faces, process=False)
    dense, _ = trimesh.sample.sample_surface(surface, 200_000, seed=0)
    dist = cKDTree(dense).query(c.points_3d)[0]
    assert np.percentile(dist, 95) < 0.01 * model.diameter_mm
    # Even spacing along the contour and positive orientation.
    step = np.linalg.norm(np.diff(np.vstack([c.points, c.points[:1]]), axis=0), axis=1)
    assert step.max() < 2.0 * np.median(step) + 1.0
    assert signed_area(c.points) > 0


@pytest.mark.parametrize("vp", POSES)
@pytest.mark.parametrize("obj_id", [1, 6, 9])
def test_rendered_contour_matches_analytic_occluding_edges(renderer, camera, lmo_models, vp, obj_id):
    model = lmo_models[obj_id]
    pose = viewpoint_to_pose(vp)
    c = model_contour(renderer, camera, model, pose, n_points=250)
    edges = occluding_edges(model, pose)
    a = camera.project(pose.apply(edges[:, 0]))
    b = camera.project(pose.apply(edges[:, 1]))
    d = _segment_distance(c.points, a, b)
    # Contour points are pixel centres inside the silhouette: within a pixel of a generator edge.
    assert np.median(d) <= 0.75 and np.percentile(d, 98) <= 1.25


def test_tangents_follow_a_circle():
    yy, xx = np.mgrid[0:200, 0:200]
    disk = (xx + 0.5 - 100) ** 2 + (yy + 0.5 - 90) ** 2 <= 60**2
    c = mask_contour(disk, n_points=180)
    r = np.linalg.norm(c.points - [100, 90], axis=1)
    assert np.all(np.abs(r - 60) < 1.0)
    radial = np.arctan2(c.points[:, 1] - 90, c.points[:, 0] - 100)
    # The tangent is perpendicular to the radius.
    assert np.all(np.abs(np.cos(c.tangents - radial)) < 0.1)
    assert not c.occluded.any()


def test_mask_contour_flags_border_box_and_occluders():
    mask = np.zeros((100, 120), bool)
    mask[0:50, 30:90] = True  # touches the top image border
    occ = np.zeros_like(mask)
    occ[20:60, 90:110] = True  # another object touching the right side
    c = mask_contour(mask, 200, occluders=occ)
    top = c.points[:, 1] < 1.0
    right = (c.points[:, 0] > 89) & (c.points[:, 1] > 20) & (c.points[:, 1] < 50)
    assert c.occluded[top].all() and c.occluded[right].all()
    left = (c.points[:, 0] < 31) & (c.points[:, 1] > 5) & (c.points[:, 1] < 45)
    assert not c.occluded[left].any()
    boxed = mask_contour(mask, 200, box=(30, 0, 60, 30))
    assert boxed.occluded[(boxed.points[:, 1] > 10) & (boxed.points[:, 0] < 31)].all()


def test_empty_mask_and_invisible_model(renderer, camera, box_model):
    with pytest.raises(FineposeError, match="empty mask"):
        mask_contour(np.zeros((10, 10), bool))
    with pytest.raises(FineposeError, match="projects to nothing"):
        model_contour(renderer, camera, box_model, Pose(np.eye(3), [0, 0, -500.0]))


def test_mask_boundaries_give_the_outer_boundary_other_regions_and_holes():
    """A square frame with a 12 x 12 px window, a 2 x 2 px pinhole and an island inside the window;
    a smaller blob elsewhere with its own hole: the outer boundary is `_outer_boundary`'s; of the
    holes, the frame's window alone comes back, as the frame's pixels bordering it, running so that
    the tangent turned by -90 deg points into the window; of the other regions, the blob."""
    from finepose.render.contour import _oriented, _outer_boundary, mask_boundaries, tangent_angles

    mask = np.zeros((80, 120), bool)
    mask[10:60, 10:60] = True
    mask[20:32, 20:32] = False       # the window: 144 px
    mask[25:27, 25:27] = True        # an island in it
    mask[45:47, 45:47] = False       # a pinhole: 4 px
    mask[10:30, 80:100] = True       # a smaller region, with a hole of its own
    mask[15:25, 85:95] = False
    outer, others, holes = mask_boundaries(mask, min_area_px=16.0)
    np.testing.assert_array_equal(outer, _oriented(_outer_boundary(mask, "test")))
    (hole,) = holes
    x, y = hole[:, 0], hole[:, 1]
    assert mask[y, x].all() and x.min() == 19 and x.max() == 32 and y.min() == 19 and y.max() == 32
    assert signed_area(hole.astype(float)) < 0
    pts = hole + 0.5
    t = tangent_angles(pts, 2)
    normal = np.column_stack([np.sin(t), -np.cos(t)])
    to_centre = np.array([26.0, 26.0]) - pts
    assert (np.einsum("ij,ij->i", normal, to_centre) > 0).mean() > 0.95
    assert len(mask_boundaries(mask, min_area_px=1.0)[2]) == 2  # the pinhole too
    with pytest.raises(FineposeError, match="empty mask"):
        mask_boundaries(np.zeros((5, 5), bool))
    # The other regions: the smaller blob (the island in the window is under 16 px).
    (other,) = others
    assert signed_area(other.astype(float)) > 0 and mask[other[:, 1], other[:, 0]].all()
    assert (other[:, 0].min(), other[:, 0].max(), other[:, 1].min(), other[:, 1].max()) == (80, 99, 10, 29)
