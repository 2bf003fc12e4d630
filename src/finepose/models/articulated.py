"""Articulated objects (thesis §3.2.3): rigid links joined by revolute and prismatic joints, loaded
from URDF.

A configuration ``q`` maps every movable joint's name to its value (radians for revolute joints,
mm for prismatic ones). Fixed joints are folded into their parent link at load. The model frame is
the root link's frame; ``link_transforms(q)`` gives every link's frame in it (forward kinematics),
so a point ``p`` of link ``l`` sits at ``pose.apply(T_l[:3, :3] @ p + T_l[:3, 3])`` in the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from finepose.errors import FineposeError
from finepose.geometry.pose import rotation_exp
from finepose.models.object_model import ObjectModel

JOINT_TYPES = ("revolute", "prismatic")


@dataclass
class Joint:
    """A movable joint: ``origin`` (4x4, mm) places the child frame in the parent frame at value 0;
    the child then turns about (revolute, rad) or slides along (prismatic, mm) the unit ``axis``
    of that frame, within ``[lower, upper]``."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float

    def motion(self, value: float) -> np.ndarray:
        T = np.eye(4)
        if self.type == "revolute":
            T[:3, :3] = rotation_exp(self.axis * value)
        else:
            T[:3, 3] = self.axis * value
        return T

    @property
    def unit(self) -> str:
        return "rad" if self.type == "revolute" else "mm"


@dataclass
class ArticulatedModel:
    """Links (each an :class:`ObjectModel` in its own frame, mm) and the movable joints between them.

    ``links`` is ordered root first, every link after its parent; ``parent_of`` maps a link to the
    joint that moves it (None for the root); ``fixed`` to the fixed 4x4 that places it in its
    parent when it has no movable joint (links folded at load have none of their own)."""

    obj_id: int
    name: str
    links: list[str]
    link_models: dict[str, ObjectModel]
    joints: list[Joint]
    parent_of: dict[str, Joint | None] = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        self._by_name = {j.name: j for j in self.joints}
        index = {lk: k for k, lk in enumerate(self.links)}
        # moves[j, k]: joint j moves link k (k lies below j in the tree); links come root first.
        self._moves = np.zeros((len(self.joints), len(self.links)), bool)
        for jn, j in enumerate(self.joints):
            for k, lk in enumerate(self.links):
                pj = self.parent_of.get(lk)
                self._moves[jn, k] = pj is not None and (pj is j or self._moves[jn, index[pj.parent]])
        number = {id(j): n for n, j in enumerate(self.joints)}
        # Per link: (parent link's index, joint, joint's index), None for the root.
        self._chain = [None if (j := self.parent_of.get(lk)) is None else (index[j.parent], j, number[id(j)])
                       for lk in self.links]
        self._joint_parent = np.array([index[j.parent] for j in self.joints], int)
        self._joint_origins = np.array([j.origin for j in self.joints], float).reshape(-1, 4, 4)

    # ---------------------------------------------------------------- configurations
    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    def default_q(self) -> dict[str, float]:
        """Every joint at 0, or at the middle of its range when 0 is outside it."""
        return {j.name: (0.0 if j.lower <= 0.0 <= j.upper else 0.5 * (j.lower + j.upper)) for j in self.joints}

    def check_q(self, q: Mapping[str, float], what: str = "joint values") -> dict[str, float]:
        unknown = sorted(set(q) - set(self._by_name))
        if unknown:
            raise FineposeError(f"{what}: {self.name} has no joint(s) {', '.join(unknown)} (joints: {', '.join(self.joint_names)})")
        out = self.default_q()
        out.update({k: float(v) for k, v in q.items()})
        return out

    def clip_q(self, q: Mapping[str, float]) -> dict[str, float]:
        return {j.name: float(np.clip(q[j.name], j.lower, j.upper)) for j in self.joints}

    def q_vector(self, q: Mapping[str, float]) -> np.ndarray:
        return np.array([q[j.name] for j in self.joints], dtype=np.float64)

    def q_dict(self, values: np.ndarray) -> dict[str, float]:
        return {j.name: float(v) for j, v in zip(self.joints, values)}

    # ---------------------------------------------------------------- kinematics
    def link_transforms(self, q: Mapping[str, float]) -> dict[str, np.ndarray]:
        """Every link's frame in the model (root) frame at configuration ``q`` (4x4, mm)."""
        return dict(zip(self.links, self.link_transforms_array(self.q_vector(self.check_q(q)))))

    def link_transforms_array(self, q: np.ndarray) -> np.ndarray:
        """The links' frames (L, 4, 4) in the order of ``links`` at the joint values ``q`` (nq,)
        in the order of ``joints``; unchecked (hot loops)."""
        T = np.empty((len(self.links), 4, 4))
        for k, c in enumerate(self._chain):
            T[k] = np.eye(4) if c is None else T[c[0]] @ c[1].origin @ c[1].motion(q[c[2]])
        return T

    def joint_frames_array(self, links: np.ndarray) -> np.ndarray:
        """Every joint's frame (nq, 4, 4) at value 0 in the model frame, given the links' frames
        (L, 4, 4) from :meth:`link_transforms_array` (its own value moves the child, not the frame)."""
        return links[self._joint_parent] @ self._joint_origins

    def joint_moves(self) -> np.ndarray:
        """(nq, L) bool: joint ``j`` moves link ``k`` (``k`` lies below ``j``)."""
        return self._moves

    def posed_links(self, q: Mapping[str, float]) -> list[tuple[str, ObjectModel, np.ndarray]]:
        """(link name, link model, link-to-model 4x4) for every link with geometry."""
        T = self.link_transforms(q)
        return [(lk, self.link_models[lk], T[lk]) for lk in self.links if lk in self.link_models]

    def posed(self, q: Mapping[str, float]) -> ObjectModel:
        """One rigid mesh of the whole object at ``q`` (model frame, mm), with its links' colours."""
        parts = self.posed_links(q)
        offsets = np.cumsum([0] + [len(m.vertices) for _, m, _ in parts[:-1]])
        colored = all(m.vertex_colors is not None for _, m, _ in parts)
        return ObjectModel(
            obj_id=self.obj_id, name=self.name, vertices=self._stack(parts).astype(np.float32),
            faces=np.vstack([m.faces + k for (_, m, _), k in zip(parts, offsets)]),
            vertex_normals=np.vstack([m.vertex_normals @ T[:3, :3].T for _, m, T in parts]).astype(np.float32),
            vertex_colors=np.vstack([m.vertex_colors for _, m, _ in parts]).astype(np.float32) if colored else None)

    @staticmethod
    def _stack(parts) -> np.ndarray:
        return np.vstack([m.vertices @ T[:3, :3].T + T[:3, 3] for _, m, T in parts])

    def vertices(self, q: Mapping[str, float]) -> np.ndarray:
        """All link vertices in the model frame at ``q`` (V, 3), mm, in the same order for every
        configuration (so the pose metrics can pair them)."""
        return self._stack(self.posed_links(q)).astype(np.float64)

    def diameter_at(self, q: Mapping[str, float] | None = None) -> float:
        """The diameter (mm) at configuration ``q`` (default: :meth:`default_q`); remembered per
        configuration (each alignment asks for its start's)."""
        q = q or self.default_q()
        key = tuple(sorted((k, float(v)) for k, v in q.items()))
        cache = self.__dict__.setdefault("_diameters", {})
        if key not in cache:
            if len(cache) > 256:
                cache.clear()
            cache[key] = self.posed(q).diameter_mm
        return cache[key]

    @property
    def diameter_mm(self) -> float:
        """The diameter at the default configuration (mm)."""
        return self.diameter_at()

    @property
    def has_color(self) -> bool:
        return all(m.has_color for m in self.link_models.values())

    def joint_errors(self, q_est: Mapping[str, float], q_true: Mapping[str, float]) -> dict[str, float]:
        """Per joint |estimate - truth|: degrees for revolute joints, mm for prismatic ones."""
        return {j.name: float(abs(q_est[j.name] - q_true[j.name]) * (180.0 / np.pi if j.type == "revolute" else 1.0))
                for j in self.joints}

    def perturbed_q(self, q: Mapping[str, float], rng: np.random.Generator, angle_deg: float = 20.0,
                    range_frac: float = 0.2) -> dict[str, float]:
        """``q`` with every revolute joint off by ``angle_deg`` and every prismatic one by
        ``range_frac`` of its range, each with a random sign, clipped to the limits."""
        out = {}
        for j in self.joints:
            step = np.radians(angle_deg) if j.type == "revolute" else range_frac * (j.upper - j.lower)
            out[j.name] = float(np.clip(q[j.name] + (1 if rng.uniform() < 0.5 else -1) * step, j.lower, j.upper))
        return out

    def grid_q(self, step_deg: float = 60.0, prismatic_steps: int = 3) -> list[dict[str, float]]:
        """A few configurations that cover the joints' ranges: each revolute joint at the centres
        of ``ceil(range / step_deg)`` equal parts of its range (prismatic ones: of
        ``prismatic_steps`` parts), every combination, the first joint varying slowest. No joint
        value is then more than half a part (``step_deg / 2``) from one of the grid's."""
        if step_deg <= 0 or prismatic_steps < 1:
            raise FineposeError(f"{self.name}: the joint grid needs step_deg > 0 and prismatic_steps >= 1, "
                                f"got {step_deg} and {prismatic_steps}")
        axes = []
        for j in self.joints:
            span = j.upper - j.lower
            n = max(1, int(np.ceil(np.degrees(span) / step_deg - 1e-3))) if j.type == "revolute" else prismatic_steps
            axes.append(j.lower + (np.arange(n) + 0.5) * span / n)
        grids = np.meshgrid(*axes, indexing="ij") if axes else []
        flat = np.stack([g.ravel() for g in grids], axis=1) if axes else np.zeros((1, 0))
        return [self.q_dict(row) for row in flat]

    def sample_q(self, rng: np.random.Generator) -> dict[str, float]:
        """A configuration uniform within the limits."""
        return {j.name: float(rng.uniform(j.lower, j.upper)) for j in self.joints}


# ---------------------------------------------------------------- URDF
def rigid_model(model: "ObjectModel | ArticulatedModel", joints: Mapping[str, float] | None = None) -> ObjectModel:
    """The rigid mesh to render or measure: ``model`` itself, or an articulated model posed at
    ``joints`` (name -> rad / mm; missing ones at :meth:`ArticulatedModel.default_q`). A posed mesh
    is a new object each call: a renderer that drew it should ``forget`` it."""
    if isinstance(model, ArticulatedModel):
        return model.posed(model.check_q(joints or {}))
    return model


def _mesh_path(urdf: Path, link: str, filename: str) -> Path:
    name = filename
    for prefix in ("file://", "package://"):
        if name.startswith(prefix):
            name = name[len(prefix):]
            if prefix == "package://":
                name = name.split("/", 1)[1] if "/" in name else name
    p = Path(name)
    if not p.is_absolute():
        p = urdf.parent / p
    if not p.is_file():
        raise FineposeError(f"{urdf}: link {link!r}: mesh file {filename!r} not found (looked at {p})")
    return p


def load_urdf(path: str | Path, obj_id: int = 1, scale: float = 1000.0) -> ArticulatedModel:
    """An articulated model from a URDF file (meshes relative to it). ``scale`` converts the URDF's
    lengths to mm (URDF uses metres: 1000). Revolute and prismatic joints need ``<limit lower
    upper>``; fixed joints are folded into their parent link; any other joint type, a link with two
    parents, a cycle or several roots is refused with the file and element named."""
    import xml.etree.ElementTree as ET

    import yourdfpy

    from finepose.models.object_model import load_mesh

    path = Path(path)
    if not path.is_file():
        raise FineposeError(f"{path}: no such URDF file")
    try:
        ET.parse(path)
    except ET.ParseError as exc:
        raise FineposeError(f"{path}: not valid XML ({exc})") from None
    try:
        urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False, build_collision_scene_graph=False,
                                  load_collision_meshes=False)
    except Exception as exc:  # yourdfpy's own errors and malformed elements
        raise FineposeError(f"{path}: cannot read the URDF ({type(exc).__name__}: {exc})") from None
    robot = urdf.robot
    link_names = [lk.name for lk in robot.links]
    if not link_names:
        raise FineposeError(f"{path}: no links")
    parents: dict[str, object] = {}
    for j in robot.joints:
        if j.type not in JOINT_TYPES + ("fixed",):
            raise FineposeError(f"{path}: joint {j.name!r} has type {j.type!r}; finepose handles revolute, prismatic and fixed")
        for end in (j.parent, j.child):
            if end not in link_names:
                raise FineposeError(f"{path}: joint {j.name!r} names link {end!r}, which the file does not define")
        if j.child in parents:
            raise FineposeError(f"{path}: link {j.child!r} has two parent joints ({parents[j.child].name!r}, {j.name!r})")
        parents[j.child] = j
        if j.type in JOINT_TYPES:
            lim = j.limit
            if lim is None or lim.lower is None or lim.upper is None:
                raise FineposeError(f"{path}: joint {j.name!r} ({j.type}) has no <limit lower=... upper=...>")
            if not lim.lower <= lim.upper:
                raise FineposeError(f"{path}: joint {j.name!r}: lower limit {lim.lower} above upper {lim.upper}")
    roots = [lk for lk in link_names if lk not in parents]
    if len(roots) != 1:
        raise FineposeError(f"{path}: the joints form a cycle or leave {len(roots)} root links ({', '.join(roots) or 'none'}); one tree is needed")
    # Order links root first; a link never reached from the root belongs to a cycle.
    children: dict[str, list] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    order, stack = [], [roots[0]]
    while stack:
        lk = stack.pop()
        order.append(lk)
        stack += [j.child for j in children.get(lk, [])]
    if len(order) != len(link_names):
        raise FineposeError(f"{path}: the joints form a cycle (links {', '.join(sorted(set(link_names) - set(order)))})")

    def origin_mm(T) -> np.ndarray:
        T = np.eye(4) if T is None else np.array(T, dtype=np.float64)
        T[:3, 3] *= scale
        return T

    # Fold fixed joints: a link fixed to its parent moves with the nearest movable ancestor.
    carrier: dict[str, tuple[str, np.ndarray]] = {}  # link -> (link it is folded into, transform into it)
    for lk in order:
        j = parents.get(lk)
        if j is not None and j.type == "fixed":
            base, T0 = carrier.get(j.parent, (j.parent, np.eye(4)))
            carrier[lk] = (base, T0 @ origin_mm(j.origin))
    pieces: dict[str, list[ObjectModel]] = {}
    links_by_name = {lk.name: lk for lk in robot.links}
    for lk in order:
        base, T_base = carrier.get(lk, (lk, np.eye(4)))
        for k, vis in enumerate(links_by_name[lk].visuals):
            geom = vis.geometry
            if geom is None or geom.mesh is None:
                raise FineposeError(f"{path}: link {lk!r}: visual {k} is not a <mesh> (only meshes are supported)")
            mfile = _mesh_path(path, lk, geom.mesh.filename)
            s = geom.mesh.scale
            s = np.ones(3) if s is None else np.broadcast_to(np.asarray(s, dtype=np.float64), (3,))
            m = load_mesh(mfile)
            V = m.vertices.astype(np.float64) * s * scale
            T = T_base @ origin_mm(vis.origin)
            V = V @ T[:3, :3].T + T[:3, 3]
            N = m.vertex_normals @ T[:3, :3].T
            col = m.vertex_colors
            mat = vis.material
            if col is None and mat is not None and mat.color is not None and mat.color.rgba is not None:
                col = np.tile(np.asarray(mat.color.rgba[:3], np.float32), (len(V), 1))
            pieces.setdefault(base, []).append(ObjectModel(obj_id=obj_id, name=f"{lk}", vertices=V.astype(np.float32),
                                                           faces=m.faces, vertex_normals=N, vertex_colors=col))
    link_models = {lk: _merge(ms, lk, obj_id) for lk, ms in pieces.items()}
    movable = [lk for lk in order if lk not in carrier]
    joints, parent_of = [], {}
    for lk in movable:
        j = parents.get(lk)
        if j is None:
            parent_of[lk] = None
            continue
        base, T_base = carrier.get(j.parent, (j.parent, np.eye(4)))
        axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
        if np.linalg.norm(axis) < 1e-9:
            raise FineposeError(f"{path}: joint {j.name!r} has a zero axis")
        s = 1.0 if j.type == "revolute" else scale
        J = Joint(j.name, j.type, base, lk, T_base @ origin_mm(j.origin), axis / np.linalg.norm(axis),
                  float(j.limit.lower) * s, float(j.limit.upper) * s)
        joints.append(J)
        parent_of[lk] = J
    if not link_models:
        raise FineposeError(f"{path}: no link has a mesh")
    return ArticulatedModel(obj_id=obj_id, name=robot.name or path.stem, links=movable, link_models=link_models,
                            joints=joints, parent_of=parent_of, source=str(path))


def _merge(ms: list[ObjectModel], name: str, obj_id: int) -> ObjectModel:
    if len(ms) == 1:
        m = ms[0]
        m.name = name
        return m
    n = np.cumsum([0] + [len(m.vertices) for m in ms[:-1]])
    colored = all(m.vertex_colors is not None for m in ms)
    return ObjectModel(
        obj_id=obj_id, name=name, vertices=np.vstack([m.vertices for m in ms]),
        faces=np.vstack([m.faces + k for m, k in zip(ms, n)]),
        vertex_normals=np.vstack([m.vertex_normals for m in ms]),
        vertex_colors=np.vstack([m.vertex_colors for m in ms]) if colored else None,
    )
