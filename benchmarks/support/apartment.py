"""A synthetic stand-in for OMPL.app's Apartment problem (the piano-moving problem).

The real ``Apartment_env.dae`` (3.9 MB, OMPL.app ``resources/3D``) is not installed here: no
package ships it and ../shared holds only Easy and cubicles. This module writes a problem made to
be read the same way and to stress the same things, all measured from the real files' layout:

- a SketchUp-8-style COLLADA file: hundreds of ``<geometry>`` elements, each face written twice
  (front and back, own vertices and normals, reversed winding), ``<lines>`` for the edges, one
  ``<node>`` whose ``<matrix>`` turns the Z-up model into the file's frame with a translation (as
  Apartment's ``instance_0``), furniture placed as components (``<instance_node>`` of
  ``<library_nodes>`` with their own matrices), seven-decimal numbers;
- a floor plan about 681 wide in OMPL's extent (the bounds come from the environment's box, as
  Apartment.cfg gives no ``volume``): four rooms, walls 5 thick and 96 high, doors 56 wide, so the
  piano (58 x 28 x 51) must turn a quarter to pass the second door;
- the defects of real exports: skirting boards 0.197 thick, a picture hung 0.0006 off a wall (the
  0.0006 sliver the issue measured), zero-area and needle triangles, a rug coplanar with the floor;
- thin real parts: chair legs 2.5 across, table legs, shelf boards 0.75 thick;
- Apartment.cfg's start and goal (x, y, z and the turn about -z) and a ``.path`` in OMPL's
  ``Compound state`` printout, a valid solution through both doors (``tests`` check it with FCL).

``triangles`` sets the environment's triangle count (both sides counted, as in the file): the
default is about the real file's (3.9 MB of SketchUp text is about 28 000 triangles); the load
benchmark also writes a 10^5-triangle version (the chairs get finer legs).
"""

from __future__ import annotations

import math
import os

import numpy as np

#: Apartment.cfg's query (positions; orientation: theta about -z)
START = (241.81, 106.15, 36.46)
GOAL = (-31.19, -99.85, 36.46)
THETA = 3.12413936107

#: the loader's Y-up -> Z-up map is (x, y, z) -> (x, z, -y); files hold its inverse
_TO_FILE = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
#: the environment node's translation in the file frame (Apartment's instance_0 has one too)
_ENV_SHIFT = np.array([-73.7628743, 0.0283211, -179.5948112])


def _box(lo, hi) -> tuple[np.ndarray, list]:
    """Quads (4 corners each, outward counter-clockwise) of an axis-aligned box."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    c = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], float)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return c, quads


def _cylinder(centre, radius, z0, z1, n) -> tuple[np.ndarray, list]:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], 1)
    c = np.concatenate([np.column_stack([ring, np.full(n, z0)]), np.column_stack([ring, np.full(n, z1)])])
    polys = [list(range(n - 1, -1, -1)), list(range(n, 2 * n))]
    polys += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    return c, polys


class _Geometry:
    """One SketchUp-style <geometry>: faces as fans, each written front and back."""

    def __init__(self):
        self.tris: list[np.ndarray] = []  # (k, 3, 3) vertex positions

    def add(self, corners, polys):
        for p in polys:
            v = corners[p]
            self.tris.append(np.stack([np.stack([v[0], v[i], v[i + 1]]) for i in range(1, len(p) - 1)]))

    def add_raw(self, tri):
        self.tris.append(np.asarray(tri, float).reshape(-1, 3, 3))

    def count(self) -> int:
        return 2 * sum(len(t) for t in self.tris)

    def xml(self, gid: int, offset: np.ndarray) -> str:
        """The geometry's text, vertices at model coordinates minus ``offset``."""
        t = np.concatenate(self.tris)
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(ln > 0, n / np.where(ln > 0, ln, 1), 0.0)
        front = t.reshape(-1, 3)
        back = t[:, ::-1].reshape(-1, 3)  # the back face: reversed winding, its own vertices
        pos = np.concatenate([front, back]) - offset
        nor = np.concatenate([np.repeat(n, 3, 0), -np.repeat(n, 3, 0)])
        idx = np.arange(len(pos))
        fmt = lambda a: " ".join(f"{x:.7f}" for x in a.ravel())
        k = len(pos)
        edges = " ".join(f"{3 * i} {3 * i + 1}" for i in range(min(len(t), 50)))
        return (f'<geometry id="ID{gid}"><mesh>\n<source id="ID{gid}p"><float_array id="ID{gid}pa" count="{3 * k}">'
                f'{fmt(pos)}</float_array><technique_common><accessor count="{k}" source="#ID{gid}pa" stride="3">'
                '<param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>'
                f'</accessor></technique_common></source>\n<source id="ID{gid}n"><float_array id="ID{gid}na" '
                f'count="{3 * k}">{fmt(nor)}</float_array><technique_common><accessor count="{k}" '
                f'source="#ID{gid}na" stride="3"><param name="X" type="float"/><param name="Y" type="float"/>'
                f'<param name="Z" type="float"/></accessor></technique_common></source>\n<vertices id="ID{gid}v">'
                f'<input semantic="POSITION" source="#ID{gid}p"/><input semantic="NORMAL" source="#ID{gid}n"/>'
                f'</vertices>\n<triangles count="{k // 3}" material="Material2"><input offset="0" semantic="VERTEX" '
                f'source="#ID{gid}v"/><p>{" ".join(map(str, idx))}</p></triangles>\n<lines count="{min(len(t), 50)}" '
                f'material="Material2"><input offset="0" semantic="VERTEX" source="#ID{gid}v"/><p>{edges}</p>'
                '</lines></mesh></geometry>\n')


_HEADER = ('<?xml version="1.0" encoding="UTF-8" standalone="no" ?>\n<COLLADA '
           'xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">\n<asset><contributor>'
           '<authoring_tool>pathmod synthetic apartment (SketchUp 8 layout)</authoring_tool></contributor>'
           '<up_axis>Z_UP</up_axis></asset>\n')


def _matrix(rot: np.ndarray, shift) -> str:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, shift
    return "<matrix>" + " ".join(f"{x:.7f}" for x in m.ravel()) + "</matrix>"


def _write(path: str, geoms: list[_Geometry], components: list[tuple[_Geometry, list]], shift) -> int:
    """World geometries under one node (matrix: Z-up -> file frame, plus ``shift``); components
    as library nodes instanced at (x, y, yaw) in the model's Z-up frame."""
    parts, gid, inst, lib = [_HEADER, "<library_geometries>\n"], 10, [], []
    # the node maps x to matrix @ x + shift and the loader turns that Z-up again: a model point
    # x comes out at x + (Z-up of shift), so the geometry is written at x - that offset
    offset = _TO_FILE.T @ np.asarray(shift, float)
    for g in geoms:
        parts.append(g.xml(gid, offset))
        inst.append(f'<instance_geometry url="#ID{gid}"/>')
        gid += 1
    for c, (g, places) in enumerate(components):  # inside the same node: model coordinates
        parts.append(g.xml(gid, np.zeros(3)))
        lib.append(f'<node id="C{c}" name="component_{c}"><instance_geometry url="#ID{gid}"/></node>')
        for x, y, yaw in places:
            r = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
            inst.append(f'<node name="instance">{_matrix(r, np.array([x, y, 0.0]) - offset)}'
                        f'<instance_node url="#C{c}"/></node>')
        gid += 1
    parts.append("</library_geometries>\n<library_nodes>\n" + "\n".join(lib) + "\n</library_nodes>\n")
    parts.append('<library_visual_scenes><visual_scene id="ID1"><node name="SketchUp"><node id="ID2" name="instance_0">'
                 + _matrix(_TO_FILE, shift) + "\n" + "\n".join(inst) + "\n</node></node></visual_scene>"
                 "</library_visual_scenes>\n<scene><instance_visual_scene url=\"#ID1\"/></scene>\n</COLLADA>\n")
    with open(path, "w") as f:
        f.write("".join(parts))
    return sum(g.count() for g in geoms) + sum(g.count() * len(p) for g, p in components)


def _walls() -> list[tuple]:
    """Wall boxes (lo, hi): outer rectangle and three inner walls with 56-wide, 84-high doors."""
    T, H, D = 5.0, 96.0, 84.0
    X0, X1, Y0, Y1 = -95.0, 300.0, -135.0, 160.0
    w = [((X0 - T, Y0 - T, 0), (X1 + T, Y0, H)), ((X0 - T, Y1, 0), (X1 + T, Y1 + T, H)),
         ((X0 - T, Y0, 0), (X0, Y1, H)), ((X1, Y0, 0), (X1 + T, Y1, H))]

    def with_door(axis, at, lo, hi, d0, d1):  # a wall along `axis` from lo to hi, door [d0, d1]
        out = []
        for a, b in ((lo, d0), (d1, hi)):
            out.append((a, b, 0.0, H))
        out.append((d0, d1, D, H))  # the lintel
        boxes = []
        for a, b, z0, z1 in out:
            if axis == "y":  # wall along y at x = at
                boxes.append(((at - T / 2, a, z0), (at + T / 2, b, z1)))
            else:
                boxes.append(((a, at - T / 2, z0), (b, at + T / 2, z1)))
        return boxes

    w += with_door("x", 20.0, X0, -56.0, -56.0, 0.0)[:1] + with_door("x", 20.0, -56.0, 150.0, -56.0, 0.0)[1:]
    w += with_door("x", 20.0, 150.0, X1, 200.0, 256.0)  # R1 | R3
    w += with_door("y", 150.0, 20.0, Y1, 76.0, 132.0)  # living room | R1 (first door)
    w += with_door("y", 60.0, Y0, 20.0, -90.0, -34.0)  # R2 | R3
    return w


def _piano() -> _Geometry:
    g = _Geometry()
    for lo, hi in (((-29, -8, -23), (29, 12, 27)),  # body
                   ((-27, -16, 2), (27, -8, 6)),  # keyboard shelf
                   ((-27, -16, -23), (-25, -14, 2)), ((25, -16, -23), (27, -14, 2)),  # legs
                   ((-4, -10, -23), (4, -8, -19)),  # pedals
                   ((-29.5, -9, 27), (29.5, 13, 28))):  # lid
        g.add(*_box(lo, hi))
    return g


def _chair(n: int) -> _Geometry:
    g = _Geometry()
    g.add(*_box((-8, -8, 17), (8, 8, 19)))  # seat
    g.add(*_box((-8, 6, 19), (8, 8, 36)))  # back
    for x in (-6.5, 6.5):
        for y in (-6.5, 6.5):
            g.add(*_cylinder((x, y), 1.25, 0, 17, n))  # legs 2.5 across
    return g


def write_apartment(folder: str, triangles: int = 22_000, name: str = "Apartment") -> str:
    """Write ``<name>.cfg``, ``<name>_env.dae``, ``<name>_robot.dae`` and ``<name>.path`` into
    ``folder``; returns the ``.cfg``'s path."""
    os.makedirs(folder, exist_ok=True)
    g = _Geometry()
    for lo, hi in _walls():
        g.add(*_box(lo, hi))
    g.add(*_box((-95, -135, -2), (300, 160, 0)))  # the floor slab
    furniture = [((240, 25, 0), (298, 70, 22)),  # bed in R1
                 ((270, 130, 0), (298, 158, 30)),  # cabinet in R1
                 ((-90, 135, 0), (-40, 158, 32)),  # sofa in the living room
                 ((60, 140, 0), (140, 158, 36)),  # kitchen counter
                 ((10, -133, 29), (58, -105, 30.5)),  # desk top in R2
                 ((-93, -130, 0), (-81, -60, 72))]  # wardrobe in R2
    for lo, hi in furniture:
        g.add(*_box(lo, hi))
    for x in (11, 56):  # desk legs
        for y in (-132, -107):
            g.add(*_box((x - 1, y - 1, 0), (x + 1, y + 1, 29)))
    for z in (10, 30, 50, 70):  # a shelf against R2's east wall: boards 0.75 thick
        g.add(*_box((50, -130, z), (57.4, -100, z + 0.75)))
    # export defects: skirting boards 0.197 thick, a picture 0.0006 off a wall, a rug on the floor
    g.add(*_box((-95, 157.5 - 0.197, 0), (300, 157.5, 4)))  # (touches nothing: in front of the wall)
    g.add(*_box((-90, -135, 0), (-40, -135 + 0.197, 4)))
    g.add(*_box((200, 160 - 0.5 - 0.0006, 40), (240, 160 - 0.0006, 70)))  # the picture, 0.0006 off
    g.add_raw([[(-60, 40, 0), (20, 40, 0), (20, 120, 0)], [(-60, 40, 0), (20, 120, 0), (-60, 120, 0)]])  # rug
    g.add_raw([[(0, -135, 10), (10, -135, 10), (20, -135, 10)],  # zero-area (collinear) triangles
               [(300, 0, 0), (300, 0, 96), (300, 1e-4, 48)]])  # a needle
    # chairs (components, instanced by matrix) in R3 and around the living room's table; their
    # legs' segment count sets the triangle count
    places = [(x, y, 0.3 * i) for i, (x, y) in enumerate((x, y) for x in np.arange(80, 291, 30)
                                                          for y in np.arange(-120, 6, 28))]
    base = g.count()
    per_leg = max(8, int((triangles - base) / max(len(places), 1) / 2 / 4 / 4))
    chair = _chair(per_leg)
    # most chairs written out as geometries of their own (as SketchUp writes most objects: the
    # real file's size comes from that), a few as one component instanced by matrix
    geoms = [g]
    for x, y, yaw in places[8:]:
        c = _Geometry()
        r = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        c.tris = [t @ r.T + (x, y, 0.0) for t in chair.tris]
        geoms.append(c)
    env = os.path.join(folder, f"{name}_env.dae")
    n = _write(env, geoms, [(chair, places[:8])], _ENV_SHIFT)
    robot = os.path.join(folder, f"{name}_robot.dae")
    _write(robot, [_piano()], [], np.array([-37.1341342, -7.6245821, -128.7159178]))
    cfg = os.path.join(folder, f"{name}.cfg")
    with open(cfg, "w") as f:
        f.write(f"[problem]\nname=apartment_piano\nrobot = {name}_robot.dae\nworld = {name}_env.dae\n"
                + "".join(f"{w}.{c} = {v}\n" for w, p in (("start", START), ("goal", GOAL)) for c, v in zip("xyz", p))
                + "".join(f"{w}.theta = {THETA}\n{w}.axis.x = 0.0\n{w}.axis.y = 0.0\n{w}.axis.z = -1.0\n"
                          for w in ("start", "goal")))
    _write_path(os.path.join(folder, f"{name}.path"))
    write_apartment.triangles = n
    return cfg


def _write_path(path: str) -> None:
    """A valid solution: west through the first door, a quarter turn in the living room, south
    through the second door, the turn back, to the goal (OMPL's Compound state printout)."""
    yaw0 = -THETA  # theta about -z
    way = [(START, yaw0), ((180, 104, 36.46), yaw0), ((118, 104, 36.46), yaw0),
           ((-28, 92, 36.46), yaw0 + math.pi / 2), ((-28, 50, 36.46), yaw0 + math.pi / 2),
           ((-28, -10, 36.46), yaw0 + math.pi / 2), ((-30, -60, 36.46), yaw0 + math.pi / 4), (GOAL, yaw0)]
    lines = []
    for i in range(len(way) - 1):
        (p0, a0), (p1, a1) = way[i], way[i + 1]
        k = 12
        for s in np.arange(k) / k:
            p = np.asarray(p0) + s * (np.asarray(p1) - np.asarray(p0))
            a = a0 + s * (a1 - a0)
            lines.append((p, a))
    lines.append((np.asarray(GOAL), yaw0))
    with open(path, "w") as f:
        for p, a in lines:
            f.write("Compound state [\nRealVectorState [%g %g %g]\nSO3State [0 0 %g %g]\n]\n"
                    % (p[0], p[1], p[2], math.sin(a / 2), math.cos(a / 2)))
