"""Rigid object-to-camera pose: ``x_cam = R @ x_model + t`` (t in mm)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from finepose.errors import FineposeError

_ROT_TOL = 2e-2  # real annotations (LM-O) deviate by up to ~2e-3


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to a 3x3 matrix in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def skew(w: np.ndarray) -> np.ndarray:
    """The 3x3 matrix ``[w]x`` with ``[w]x v = w x v``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector ``w`` (3,), radians (Rodrigues; a closed form that hot
    loops call far faster than SciPy's ``Rotation``)."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    xx, yy, zz = x * x, y * y, z * z
    theta2 = xx + yy + zz
    if theta2 < 1e-16:
        a, b = 1.0, 0.5
    else:
        theta = np.sqrt(theta2)
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta2
    # I + a [w]x + b [w]x^2, written out ([w]x^2 = w w^T - |w|^2 I)
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return np.array([[1.0 - b * (yy + zz), bxy - a * z, bxz + a * y],
                     [bxy + a * z, 1.0 - b * (xx + zz), byz - a * x],
                     [bxz - a * y, byz + a * x, 1.0 - b * (xx + yy)]])


def turns_about_camera_axes(pose: "Pose", angle_deg: float, centre: np.ndarray | None = None,
                            in_plane: bool = False) -> list["Pose"]:
    """``pose`` turned by +-``angle_deg`` about the camera's x and y axes (in that order: +x, -x,
    +y, -y; then +z, -z with ``in_plane``) through ``centre`` (camera frame, mm; default the model
    origin ``pose.t``). The x and y turns are the out-of-plane ones, which an outline shows least."""
    c = pose.t if centre is None else np.asarray(centre, dtype=np.float64)
    out = []
    axes = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)) + (((0, 0, 1), (0, 0, -1)) if in_plane else ())
    for axis in axes:
        dR = Rotation.from_rotvec(np.radians(angle_deg) * np.array(axis, float)).as_matrix()
        out.append(Pose(dR @ pose.R, pose.t if centre is None else dR @ (pose.t - c) + c))
    return out


def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3) at the rotation vector ``w`` (3,): ``exp(w + d) = exp(J(w) d) exp(w)``
    to first order in ``d``."""
    theta = float(np.sqrt(w @ w))
    K = skew(w)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K + (K @ K) / 6.0
    return np.eye(3) + ((1.0 - np.cos(theta)) / theta**2) * K + ((theta - np.sin(theta)) / theta**3) * (K @ K)


def so3_left_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_left_jacobian`: ``log(exp(d) exp(w)) = w + J^-1(w) d`` to first order."""
    theta = float(np.sqrt(w @ w))
    K = skew(w)
    if theta < 1e-6:
        return np.eye(3) - 0.5 * K + (K @ K) / 12.0
    return np.eye(3) - 0.5 * K + (1.0 / theta**2 - 1.0 / (2.0 * theta * np.tan(0.5 * theta))) * (K @ K)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (radians) of a rotation matrix (closed form; fast for small angles)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if np.pi - angle < 1e-4:
        return Rotation.from_matrix(R).as_rotvec()  # near a half turn the closed form loses the axis
    return angle / (2.0 * np.sin(angle)) * w


def check_rotation(R: Any, name: str = "pose", tol: float = _ROT_TOL) -> np.ndarray:
    """Return ``R`` as a clean 3x3 rotation, or raise a one-line error saying why it is not one."""
    try:
        M = np.array(R, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FineposeError(f"{name}: R is not numeric ({exc})") from None
    if M.size != 9:
        raise FineposeError(f"{name}: R must have 9 entries (3x3), got {M.size}")
    M = M.reshape(3, 3)
    if not np.all(np.isfinite(M)):
        raise FineposeError(f"{name}: R has non-finite entries")
    ortho = float(np.abs(M.T @ M - np.eye(3)).max())
    if ortho > tol:
        raise FineposeError(f"{name}: R is not a rotation (R^T R differs from I by {ortho:.3g})")
    det = float(np.linalg.det(M))
    if det < 0:
        raise FineposeError(f"{name}: R is a reflection (det = {det:.3f}), not a rotation")
    # Already a rotation to rounding (the common case, e.g. every LM step): the SVD snap would
    # change nothing but cost as much as the rest of a pose update.
    return M if ortho < 1e-12 else nearest_rotation(M)


@dataclass(frozen=True, eq=False)
class Pose:
    """Object-to-camera rigid transform (BOP's ``cam_R_m2c``, ``cam_t_m2c``).

    ``R`` is a 3x3 rotation, ``t`` a 3-vector in millimetres. Construction checks that ``R`` is a
    rotation (to 2e-2 in R^T R) and snaps it to the nearest exact one."""

    R: np.ndarray
    t: np.ndarray
    name: str = field(default="pose", compare=False, repr=False)

    def __post_init__(self) -> None:
        R = check_rotation(self.R, self.name)
        try:
            t = np.array(self.t, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise FineposeError(f"{self.name}: t is not numeric ({exc})") from None
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise FineposeError(f"{self.name}: t must be 3 finite numbers (mm), got {np.shape(self.t)}")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # ---------------------------------------------------------------- construction
    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T: np.ndarray, name: str = "pose") -> "Pose":
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise FineposeError(f"{name}: a 4x4 matrix is needed, got shape {T.shape}")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise FineposeError(f"{name}: last row of the 4x4 matrix must be [0, 0, 0, 1]")
        return cls(T[:3, :3], T[:3, 3], name=name)

    @classmethod
    def from_rotvec(cls, rotvec: np.ndarray, t: np.ndarray) -> "Pose":
        """Rotation vector (axis * angle, radians) and translation (mm)."""
        return cls(Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix(), t)

    @classmethod
    def from_quat(cls, quat_xyzw: np.ndarray, t: np.ndarray) -> "Pose":
        """Unit quaternion in scalar-last order ``(x, y, z, w)`` (SciPy's) and translation (mm)."""
        q = np.asarray(quat_xyzw, dtype=np.float64)
        if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-12:
            raise FineposeError(f"quaternion must be 4 finite numbers, not all zero; got {q.tolist()}")
        return cls(Rotation.from_quat(q).as_matrix(), t)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], name: str = "pose") -> "Pose":
        """From ``{"R": 9 or 3x3, "t": 3}``, BOP's ``{"cam_R_m2c", "cam_t_m2c"}``, or ``{"matrix": 4x4}``."""
        if not isinstance(d, Mapping):
            raise FineposeError(f"{name}: expected a JSON object with R and t")
        if "matrix" in d:
            return cls.from_matrix(np.asarray(d["matrix"], dtype=np.float64).reshape(4, 4), name=name)
        for rk, tk in (("R", "t"), ("cam_R_m2c", "cam_t_m2c")):
            if rk in d and tk in d:
                return cls(d[rk], d[tk], name=name)
        raise FineposeError(f"{name}: expected keys 'R' and 't' (or 'cam_R_m2c' and 'cam_t_m2c')")

    # ---------------------------------------------------------------- conversions
    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def rotvec(self) -> np.ndarray:
        """Rotation vector (axis * angle, radians)."""
        return Rotation.from_matrix(self.R).as_rotvec()

    @property
    def quat(self) -> np.ndarray:
        """Unit quaternion, scalar last ``(x, y, z, w)``, with ``w >= 0``."""
        q = Rotation.from_matrix(self.R).as_quat()
        return -q if q[3] < 0 else q

    def to_dict(self) -> dict[str, list[float]]:
        """``{"R": row-major 9, "t": 3}`` in mm."""
        return {"R": self.R.reshape(-1).tolist(), "t": self.t.tolist()}

    def to_bop(self) -> dict[str, list[float]]:
        return {"cam_R_m2c": self.R.reshape(-1).tolist(), "cam_t_m2c": self.t.tolist()}

    # ---------------------------------------------------------------- algebra
    def compose(self, other: "Pose") -> "Pose":
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        return self.compose(other)

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -self.R.T @ self.t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform model-frame points (N, 3) to the camera frame."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    @property
    def camera_center_model(self) -> np.ndarray:
        """The camera centre expressed in the model frame (mm)."""
        return -self.R.T @ self.t

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Pose) and np.array_equal(self.R, other.R) and np.array_equal(self.t, other.t)

    def __hash__(self) -> int:
        return hash((self.R.tobytes(), self.t.tobytes()))

    def allclose(self, other: "Pose", atol_R: float = 1e-6, atol_t_mm: float = 1e-4) -> bool:
        return bool(np.allclose(self.R, other.R, atol=atol_R) and np.allclose(self.t, other.t, atol=atol_t_mm))

    def __repr__(self) -> str:
        angle = np.degrees(np.linalg.norm(self.rotvec))
        return f"Pose(angle={angle:.2f}deg, t=[{self.t[0]:.1f}, {self.t[1]:.1f}, {self.t[2]:.1f}] mm)"
