"""Triangle-mesh helpers: the robust thickness of a mesh (for the default checking resolution),
and MuJoCo's convex hull of a mesh.

A mesh's bounding box says little about how thin it is (an L-shaped thin wall has a large box; a
single flat panel has a box of zero thickness). ``mesh_thickness`` measures it: points are drawn
on the surface, area-weighted (trimesh), and from each a ray is cast along the triangle's normal,
both ways; the nearest other triangle hit beyond ``COINCIDENT`` of the mesh's size (nearer hits
are the back faces of double-sided exports or overlapping shells, not walls) gives a local
thickness. The mesh's thickness is a low
percentile (``PERCENTILE``) of these samples, not their minimum: a sliver or a degenerate
triangle has (almost) no area, so it draws (almost) no samples and cannot set the resolution on
its own, while a genuinely thin part covers a share of the surface and does. A mesh where fewer
than ``MIN_HIT_SHARE`` of the rays hit anything (an open surface, a lone panel) has thickness
0: it is a surface.

Rays: for a geom of a compiled scene, MuJoCo's own BVH ray caster (``mj_rayMesh``; the BVH is
built at compile time, so nothing is built again); for a bare mesh, Embree through trimesh when
``embreex`` is installed, else MuJoCo's caster on a one-mesh model. The result is cached on disk (``pathmod.cache``) keyed by a
hash of the vertices, faces and these parameters, so a service loading the same scene again pays
nothing.
"""

from __future__ import annotations

import hashlib
import os
from typing import Callable

import numpy as np

from .cache import cache_dir

#: surface samples per mesh, and the percentile of their local thickness that is the mesh's
SAMPLES = 1024
PERCENTILE = 5.0
#: below this share of hitting rays a mesh is an open surface (thickness 0)
MIN_HIT_SHARE = 0.1
#: hits nearer than this share of the mesh's diagonal are skipped: coincident or overlapping
#: shells (double-sided exports, link meshes built as unions of overlapping parts), not walls
COINCIDENT = 1e-4
_VERSION = b"thickness-v1"

#: ray(origins, directions) -> distance to the nearest hit (inf if none), in the mesh's frame
Ray = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _embree_ray(v: np.ndarray, f: np.ndarray) -> Ray | None:
    try:
        import trimesh
        from trimesh.ray import has_embree
    except ImportError:
        return None
    if not has_embree:
        return None
    from trimesh.ray.ray_pyembree import RayMeshIntersector
    r = RayMeshIntersector(trimesh.Trimesh(v, f, process=False))

    def ray(o, d):
        loc, idx, _ = r.intersects_location(o, d, multiple_hits=False)
        out = np.full(len(o), np.inf)
        out[idx] = np.linalg.norm(loc - o[idx], axis=1)
        return out
    return ray


def mujoco_ray(m, d, geom: int, world: bool = False) -> Ray:
    """Rays against one mesh geom of a compiled model (``d`` after ``mj_kinematics``), in the
    mesh's own frame (``mesh_vert``: MuJoCo recentres meshes) or, with ``world``, in world axes."""
    import mujoco
    pos, mat = np.array(d.geom_xpos[geom]), np.array(d.geom_xmat[geom]).reshape(3, 3)
    if world:
        pos, mat = np.zeros(3), np.eye(3)

    def ray(o, dirs):
        wo, wd = o @ mat.T + pos, dirs @ mat.T
        out = np.array([mujoco.mj_rayMesh(m, d, geom, a, b) for a, b in zip(wo, wd)])
        return np.where(out < 0, np.inf, out)
    return ray


def _standalone_mujoco_ray(v: np.ndarray, f: np.ndarray) -> Ray:
    import mujoco
    spec = mujoco.MjSpec()
    mesh = spec.add_mesh(name="m")
    mesh.uservert, mesh.userface = v.ravel().tolist(), f.ravel().tolist()
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    # contype 0: MuJoCo then builds no convex hull, the expensive part of compiling a big mesh
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="m", contype=0, conaffinity=0)
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return mujoco_ray(m, d, 0, world=True)  # the geom sits at the origin: world = the input's frame


def _key(v: np.ndarray, f: np.ndarray) -> str:
    h = hashlib.sha256(_VERSION)
    h.update(f"{SAMPLES} {PERCENTILE} {MIN_HIT_SHARE} {COINCIDENT}".encode())
    h.update(np.ascontiguousarray(v, np.float64).tobytes())
    h.update(np.ascontiguousarray(f, np.int64).tobytes())
    return h.hexdigest()[:32]


def _cached(key: str) -> float | None:
    try:
        with open(os.path.join(cache_dir("thickness"), key)) as fh:
            return float(fh.read())
    except (OSError, ValueError):
        return None


def _store(key: str, value: float) -> None:
    d = cache_dir("thickness")
    try:
        os.makedirs(d, exist_ok=True)
        tmp = os.path.join(d, f".{key}.{os.getpid()}")
        with open(tmp, "w") as fh:
            fh.write(repr(value))
        os.replace(tmp, os.path.join(d, key))  # atomic: a concurrent reader never sees half a file
    except OSError:
        pass  # a read-only cache costs time, not correctness


def mesh_thickness(verts, faces, ray: Ray | None = None, cache: bool = True) -> float:
    """Robust thickness of a triangle mesh (see the module docstring); 0 for a surface.

    ``ray``: a ray caster in the mesh's frame (default: Embree if installed, else MuJoCo's)."""
    v = np.asarray(verts, float).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0:
        return 0.0
    key = _key(v, f)
    if cache:
        hit = _cached(key)
        if hit is not None:
            return hit
    t = _measure(v, f, ray)
    if cache:
        _store(key, t)
    return t


def sample_surface(v: np.ndarray, f: np.ndarray, count: int, rng: np.random.Generator):
    """``count`` points on the triangles, area-weighted, and their faces: trimesh's
    ``sample.sample_surface`` (trimesh 4-5) step for step, the same numbers bit for bit from the
    same generator (``tests/test_resolution.py``), without importing trimesh (about a second of
    a cold load: scipy and more)."""
    tris = v[f]
    vec = tris[:, 1:, :] - tris[:, :2, :]  # trimesh's triangles.cross: v1 - v0, v2 - v1
    crosses = np.cross(vec[:, 0], vec[:, 1])
    weight_cum = np.cumsum(np.sqrt((crosses ** 2).sum(axis=1)) / 2.0)
    face_pick = rng.random(count) * weight_cum[-1]
    face_index = np.searchsorted(weight_cum, face_pick)
    tri_origins = v[f[:, 0]]
    tri_vectors = v[f[:, 1:]].copy()
    tri_vectors -= np.tile(tri_origins, (1, 2)).reshape((-1, 2, 3))
    tri_origins, tri_vectors = tri_origins[face_index], tri_vectors[face_index]
    lengths = rng.random((len(tri_vectors), 2, 1))
    lengths[lengths.sum(axis=1).reshape(-1) > 1.0] -= 1.0
    lengths = np.abs(lengths)
    return (tri_vectors * lengths).sum(axis=1) + tri_origins, face_index


def _measure(v: np.ndarray, f: np.ndarray, ray: Ray | None) -> float:
    tris = v[f]
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    if len(f) < 2 or not np.any(area2 > 0):
        return 0.0
    # area-weighted points on the surface, seeded: same mesh, same answer
    pts, fi = sample_surface(v, f, SAMPLES, np.random.default_rng(0))
    normals = n[fi] / area2[fi, None]
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    eps = COINCIDENT * max(diag, 1e-12)
    ray = ray or _embree_ray(v, f) or _standalone_mujoco_ray(v, f)
    dirs = np.concatenate([normals, -normals])
    dist = ray(np.concatenate([pts, pts]) + eps * dirs, dirs) + eps
    local = np.minimum(dist[:SAMPLES], dist[SAMPLES:])
    hit = local[np.isfinite(local)]
    if len(hit) < MIN_HIT_SHARE * SAMPLES:
        return 0.0
    return float(np.percentile(hit, PERCENTILE))


def hull_faces(m, mesh_id: int) -> np.ndarray | None:
    """Triangles (global vertex ids) of the convex hull MuJoCo collides a mesh as; None if none."""
    adr = int(m.mesh_graphadr[mesh_id])
    if adr < 0:
        return None
    g = m.mesh_graph[adr:]
    nv, nf = int(g[0]), int(g[1])
    off = 2 + 3 * nv + 3 * nf  # numvert, numface, vert_edgeadr, vert_globalid, edge_localid
    return np.asarray(g[off:off + 3 * nf], dtype=np.int64).reshape(nf, 3)


def mesh_is_convex(m, mesh_id: int, tol: float = 1e-6) -> bool:
    """True if MuJoCo's convex hull of the mesh is the mesh itself (every triangle lies on the
    hull's surface), i.e. MuJoCo's collision answer is exact for it."""
    va, vn = int(m.mesh_vertadr[mesh_id]), int(m.mesh_vertnum[mesh_id])
    fa, fn = int(m.mesh_faceadr[mesh_id]), int(m.mesh_facenum[mesh_id])
    v = np.asarray(m.mesh_vert[va:va + vn], float)
    hull = hull_faces(m, mesh_id)
    if hull is None or len(hull) < 4:
        return False  # flat or degenerate: MuJoCo's hull may still fill in concave outlines
    tri = v[hull]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 0
    n, p0 = n[ok] / norm[ok, None], tri[ok, 0]
    inside = v[np.unique(hull)].mean(axis=0)
    flip = np.einsum("ij,ij->i", n, inside - p0) > 0  # orient every plane outward
    n[flip] = -n[flip]
    d = np.einsum("ij,ij->i", n, p0)
    c = v[np.asarray(m.mesh_face[fa:fa + fn])].mean(axis=1)
    scale = max(float(np.ptp(v, axis=0).max()), 1e-12)
    # in chunks, in a fixed random order: a concave mesh (most real link meshes) shows an inside
    # triangle within the first chunk, instead of a faces x hull-facets product of gigabytes
    order = np.random.default_rng(0).permutation(len(c))
    for s in range(0, len(c), 512):
        part = c[order[s:s + 512]]
        gap = (part @ n.T - d[None, :]).max(axis=1)  # ~0 on the hull's surface, < 0 strictly inside
        if np.any(gap < -tol * scale):
            return False
    return True
