"""Triangle-mesh helpers: the thickness of a mesh, for the default checking resolution.

A mesh's bounding box says little about how thin it is (an L-shaped thin wall has a large box;
a single flat panel has a box of zero thickness). ``mesh_thickness`` measures it directly: from
the centroid of every triangle, a ray is cast along the triangle's normal, both ways, and the
nearest other triangle hit (beyond a tiny tolerance, so coplanar back faces of double-sided
exports do not count) gives a local thickness; the mesh's thickness is the smallest of them. For
a closed solid this is its thinnest wall (or a narrower gap between two of its parts, which only
makes the resolution finer). A mesh where no ray hits anything (an open surface, a lone panel)
has thickness 0: it is a surface.
"""

from __future__ import annotations

import numpy as np


def _ray_hits(orig: np.ndarray, dirs: np.ndarray, tris: np.ndarray, eps: float) -> np.ndarray:
    """Nearest hit distance (> eps) of each ray against all triangles (Moller-Trumbore); inf if none."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    best = np.full(len(orig), np.inf)
    chunk = max(1, 200_000 // max(1, len(tris)))
    for s in range(0, len(orig), chunk):
        o, d = orig[s:s + chunk, None, :], dirs[s:s + chunk, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("ijk,jk->ij", p, e1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o - v0[None]
        u = np.einsum("ijk,ijk->ij", tv, p) * inv
        q = np.cross(tv, e1[None])
        v = np.einsum("ijk,ijk->ij", d, q) * inv
        t = np.einsum("jk,ijk->ij", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > eps)
        best[s:s + chunk] = np.where(hit, t, np.inf).min(axis=1)
    return best


def mesh_thickness(verts, faces) -> float:
    """Smallest local thickness of a triangle mesh (see the module docstring); 0 for a surface."""
    v = np.asarray(verts, float).reshape(-1, 3)
    f = np.asarray(faces, int).reshape(-1, 3)
    if len(f) == 0:
        return 0.0
    tris = v[f]
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-12 * max(1.0, float(np.max(norm)))
    tris, n = tris[keep], n[keep] / norm[keep, None]
    if len(tris) < 2:
        return 0.0
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    eps = 1e-6 * max(diag, 1e-12)
    c = tris.mean(axis=1)
    t = np.minimum(_ray_hits(c, n, tris, eps), _ray_hits(c, -n, tris, eps))
    t = t[np.isfinite(t)]
    return float(t.min()) if len(t) else 0.0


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
    gap = (c @ n.T - d[None, :]).max(axis=1)  # ~0 on the hull's surface, < 0 strictly inside
    return bool(np.all(gap >= -tol * scale))
