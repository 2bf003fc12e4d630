"""Build the articulated example objects shipped in src/finepose/demo_data/articulated/: URDF files
(lengths in metres) with coloured binary PLY meshes beside them.

- scissors: two blades on one revolute joint (opening 0 to 45 deg);
- laptop: a base and a lid on a hinge (0 = closed, up to 120 deg open);
- ruler: a folding ruler of three segments on two revolute joints (each -150 to 150 deg).

Usage: python scripts/make_articulated_objects.py   (deterministic; overwrites the folder)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parents[1] / "src" / "finepose" / "demo_data" / "articulated"


def coloured(mesh: trimesh.Trimesh, rgb) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.tile(np.array([*rgb, 255], np.uint8), (len(mesh.vertices), 1))
    return mesh


def extrude(points_xy, height: float, z0: float, rgb) -> trimesh.Trimesh:
    from shapely.geometry import Polygon

    m = trimesh.creation.extrude_polygon(Polygon(points_xy), height)
    m.apply_translation([0, 0, z0])
    return coloured(m, rgb)


def ring(centre, r_out: float, r_in: float, height: float, z0: float, rgb) -> trimesh.Trimesh:
    from shapely.geometry import Point

    poly = Point(centre).buffer(r_out, 32).difference(Point(centre).buffer(r_in, 32))
    m = trimesh.creation.extrude_polygon(poly, height)
    m.apply_translation([0, 0, z0])
    return coloured(m, rgb)


def box(extents, centre, rgb) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    return coloured(m, rgb)


def save(mesh_parts, path: Path) -> None:
    mesh = trimesh.util.concatenate(mesh_parts)
    mesh.export(path, encoding="binary")


def urdf(name: str, links: list[str], joints: list[dict]) -> str:
    out = [f'<?xml version="1.0"?>', f'<robot name="{name}">']
    for lk in links:
        out += [f'  <link name="{lk}">', "    <visual>", f'      <geometry><mesh filename="{lk}.ply"/></geometry>',
                "    </visual>", "  </link>"]
    for j in joints:
        out += [f'  <joint name="{j["name"]}" type="{j["type"]}">', f'    <parent link="{j["parent"]}"/>',
                f'    <child link="{j["child"]}"/>', f'    <origin xyz="{j["xyz"]}" rpy="0 0 0"/>',
                f'    <axis xyz="{j["axis"]}"/>', f'    <limit lower="{j["lower"]}" upper="{j["upper"]}" effort="1" velocity="1"/>',
                "  </joint>"]
    out.append("</robot>")
    return "\n".join(out) + "\n"


def scissors(d: Path) -> None:
    steel, red, blue = (190, 192, 200), (200, 40, 40), (40, 70, 190)
    t = 0.003
    # Blade A: from the pivot (origin) to +x; its handle ring behind the pivot, below the axis.
    blade_a = extrude([(0.0, -0.006), (0.10, -0.001), (0.10, 0.002), (0.0, 0.008), (-0.03, 0.004), (-0.03, -0.006)], t, 0.0, steel)
    save([blade_a, ring((-0.05, -0.018), 0.022, 0.014, t, 0.0, red),
          extrude([(-0.03, -0.006), (-0.03, 0.004), (-0.04, -0.006)], t, 0.0, red)], d / "blade_a.ply")
    blade_b = extrude([(0.0, 0.006), (0.10, 0.001), (0.10, -0.002), (0.0, -0.008), (-0.03, -0.004), (-0.03, 0.006)], t, t, steel)
    save([blade_b, ring((-0.05, 0.018), 0.022, 0.014, t, t, blue),
          extrude([(-0.03, 0.006), (-0.03, -0.004), (-0.04, 0.006)], t, t, blue)], d / "blade_b.ply")
    (d / "scissors.urdf").write_text(urdf("scissors", ["blade_a", "blade_b"], [
        {"name": "pivot", "type": "revolute", "parent": "blade_a", "child": "blade_b", "xyz": "0 0 0", "axis": "0 0 1",
         "lower": 0.0, "upper": 0.785}]))


def laptop(d: Path) -> None:
    grey, black, silver, blue = (70, 72, 78), (20, 20, 22), (185, 188, 195), (60, 120, 210)
    w, dep, hb, hl = 0.30, 0.21, 0.018, 0.008
    save([box((w, dep, hb), (0, 0, hb / 2), grey), box((0.26, 0.09, 0.001), (0, 0.03, hb + 0.0005), black),
          box((0.08, 0.05, 0.001), (0, -0.065, hb + 0.0005), (110, 112, 120))], d / "base.ply")
    # The lid's frame sits on the hinge (back edge of the base, top); closed it lies on the base.
    save([box((w, dep, hl), (0, -dep / 2, hl / 2), silver), box((0.05, 0.05, 0.001), (0, -dep / 2, hl + 0.0005), blue),
          box((0.27, 0.18, 0.001), (0, -dep / 2, -0.0005), black)], d / "lid.ply")
    (d / "laptop.urdf").write_text(urdf("laptop", ["base", "lid"], [
        {"name": "hinge", "type": "revolute", "parent": "base", "child": "lid", "xyz": f"0 {dep / 2} {hb}", "axis": "-1 0 0",
         "lower": 0.0, "upper": 2.094}]))


def ruler(d: Path) -> None:
    yellow, orange, black = (235, 200, 40), (240, 140, 30), (25, 25, 25)
    L, W, T = 0.12, 0.02, 0.004
    for k, (name, col, z0) in enumerate((("seg1", yellow, 0.0), ("seg2", orange, T), ("seg3", yellow, 0.0))):
        parts = [box((L, W, T), (L / 2, 0, z0 + T / 2), col)]
        parts += [box((0.001, 0.006, 0.0006), (x, W / 2 - 0.003, z0 + T + 0.0003), black) for x in np.arange(0.01, L, 0.01)]
        parts.append(ring((0.0, 0.0), 0.006, 0.002, T, z0, black) if k else box((0.004, W, T), (0.002, 0, z0 + T / 2), black))
        save(parts, d / f"{name}.ply")
    (d / "ruler.urdf").write_text(urdf("ruler", ["seg1", "seg2", "seg3"], [
        {"name": "fold1", "type": "revolute", "parent": "seg1", "child": "seg2", "xyz": f"{L} 0 0", "axis": "0 0 1",
         "lower": -2.618, "upper": 2.618},
        {"name": "fold2", "type": "revolute", "parent": "seg2", "child": "seg3", "xyz": f"{L} 0 0", "axis": "0 0 1",
         "lower": -2.618, "upper": 2.618}]))


def main() -> None:
    for name, fn in (("scissors", scissors), ("laptop", laptop), ("ruler", ruler)):
        d = OUT / name
        d.mkdir(parents=True, exist_ok=True)
        fn(d)
    (OUT / "README.md").write_text(
        "# Articulated example objects\n\nBuilt for finepose by `scripts/make_articulated_objects.py` (MIT, like the package):\n"
        "URDF in metres, coloured binary PLY meshes beside each file.\n\n"
        "- `scissors/scissors.urdf`: two blades on the revolute joint `pivot` (0 to 45 deg open).\n"
        "- `laptop/laptop.urdf`: base and lid on the revolute joint `hinge` (0 closed, to 120 deg open).\n"
        "- `ruler/ruler.urdf`: a folding ruler, three segments on `fold1` and `fold2` (each -150 to 150 deg).\n")


if __name__ == "__main__":
    main()
