"""Viewpoints on a sphere around the model and their poses (SPEC section 1).

Model +Z is up. Azimuth is measured in the model XY plane from +X towards +Y, elevation from that
plane towards +Z; the camera sits at ``d * (cos(el) cos(az), cos(el) sin(az), sin(el))`` looking at
the model origin with the model's up direction pointing up in the image. Roll turns the image about
the optical axis: positive roll turns image content from +x towards +y (clockwise on screen, since
y points down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from finepose.geometry.pose import Pose


@dataclass(frozen=True)
class Viewpoint:
    """A camera on a sphere around the model: angles in degrees, distance in mm."""

    azimuth_deg: float
    elevation_deg: float
    roll_deg: float = 0.0
    distance_mm: float = 1000.0

    @property
    def direction(self) -> np.ndarray:
        """Unit vector from the model origin towards the camera, model frame."""
        return view_direction(self.azimuth_deg, self.elevation_deg)


def view_direction(azimuth_deg: float | np.ndarray, elevation_deg: float | np.ndarray) -> np.ndarray:
    """Unit vector(s) from the model origin towards the camera: (3,) or (N, 3)."""
    az = np.radians(azimuth_deg)
    el = np.radians(elevation_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def viewpoint_rotation(azimuth_deg: float, elevation_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Model-to-camera rotation of a camera at (azimuth, elevation) looking at the model origin."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    forward = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    # "Up" is d(position)/d(elevation): +Z projected onto the image plane, and still defined at
    # the poles, where it keeps turning with the azimuth instead of jumping.
    up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    down = -up
    right = np.cross(down, forward)
    R0 = np.stack([right, down, forward])  # rows: camera axes in model coordinates
    return _rot_z(np.radians(roll_deg)) @ R0


def ray_rotation(ray: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the optical axis (0, 0, 1) onto the unit ray ``ray`` (camera frame)."""
    r = np.asarray(ray, dtype=np.float64)
    r = r / np.linalg.norm(r)
    axis = np.cross([0.0, 0.0, 1.0], r)
    s = np.linalg.norm(axis)
    angle = np.arctan2(s, r[2])
    if s < 1e-12:
        return np.eye(3) if r[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return Rotation.from_rotvec(axis / s * angle).as_matrix()


def viewpoint_to_pose(vp: Viewpoint, ray: np.ndarray | None = None) -> Pose:
    """Pose of the model seen from ``vp``.

    Without ``ray`` the model origin lies on the optical axis at ``distance_mm``. With ``ray`` (a
    camera-frame direction, e.g. ``camera.pixel_rays([[u, v]])[0]`` for the object's image position)
    the model sits on that ray and the rotation includes the turn from the optical axis to the ray,
    so the object looks the same from the ray as it does from ``vp`` on the axis (no bias for
    objects away from the image centre)."""
    R = viewpoint_rotation(vp.azimuth_deg, vp.elevation_deg, vp.roll_deg)
    if ray is None:
        return Pose(R, np.array([0.0, 0.0, vp.distance_mm]))
    Rr = ray_rotation(ray)
    r = np.asarray(ray, dtype=np.float64)
    return Pose(Rr @ R, vp.distance_mm * r / np.linalg.norm(r))


def pose_to_viewpoint(pose: Pose, ray_correction: bool = True) -> Viewpoint:
    """Inverse of :func:`viewpoint_to_pose`.

    With ``ray_correction`` (default) the viewpoint is relative to the ray through the model origin,
    the one a camera at the image centre would need to see the same appearance; without it the
    optical axis is taken as the reference, as for an object at the image centre."""
    R = pose.R
    d = float(np.linalg.norm(pose.t))
    if ray_correction and d > 0:
        R = ray_rotation(pose.t).T @ R
    # The camera sits at -d * (third row of R) in model coordinates.
    c = -R[2]
    az = np.degrees(np.arctan2(c[1], c[0]))
    el = np.degrees(np.arcsin(np.clip(c[2], -1.0, 1.0)))
    M = R @ viewpoint_rotation(az, el, 0.0).T
    roll = np.degrees(np.arctan2(M[1, 0], M[0, 0]))
    return Viewpoint(float(az % 360.0), float(el), float(roll), d)


def thesis_viewpoints(distance_mm: float = 1000.0, hemisphere: str = "upper") -> list[Viewpoint]:
    """The thesis's 181 exemplar views: azimuth every 10 deg at elevations 0, 15, 30, 45, 60, plus
    one top view (elevation 90). ``hemisphere="full"`` mirrors the grid below the equator too (326
    views: elevations -60..60 and both poles), for objects that may lie on any side."""
    if hemisphere not in ("upper", "full"):
        raise ValueError(f"hemisphere must be 'upper' or 'full', got {hemisphere!r}")
    els = (0, 15, 30, 45, 60) if hemisphere == "upper" else (-60, -45, -30, -15, 0, 15, 30, 45, 60)
    views = [Viewpoint(float(az), float(el), 0.0, distance_mm) for el in els for az in range(0, 360, 10)]
    views.append(Viewpoint(0.0, 90.0, 0.0, distance_mm))
    if hemisphere == "full":
        views.append(Viewpoint(0.0, -90.0, 0.0, distance_mm))
    return views


def icosphere_directions(level: int) -> np.ndarray:
    """Unit vertices (N, 3) of an icosphere subdivided ``level`` times (12, 42, 162, 642, ... points)."""
    import trimesh

    return np.asarray(trimesh.creation.icosphere(subdivisions=int(level)).vertices, dtype=np.float64)


def icosphere_viewpoints(level: int = 2, hemisphere: str = "upper", distance_mm: float = 1000.0) -> list[Viewpoint]:
    """Near-uniform viewpoints from an icosphere: ``hemisphere`` is ``"upper"`` (elevation >= 0) or ``"full"``."""
    if hemisphere not in ("upper", "full"):
        raise ValueError(f"hemisphere must be 'upper' or 'full', got {hemisphere!r}")
    d = icosphere_directions(level)
    if hemisphere == "upper":
        d = d[d[:, 2] >= -1e-9]
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))
    order = np.lexsort((np.round(az, 6), np.round(el, 6)))
    return [Viewpoint(float(az[i]), float(el[i]), 0.0, distance_mm) for i in order]
