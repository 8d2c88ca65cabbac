"""Non-convex world meshes as convex parts, so MuJoCo's collision stays faithful to them.

(About 480 lines: the decomposition, its measure against the mesh and the scene's model with the
parts, one question each, share the cache and the parameters here.)

MuJoCo collides a mesh as its convex hull: a bin or a shelf is solid to it, and a gripper inside
the bin is "in collision". ``decompose(v, f)`` splits such a mesh into convex parts with CoACD
(collision-aware approximate convex decomposition, ``pip install coacd``), whose union follows
the mesh; ``decomposed_model(scene)`` gives the scene's model with every colliding, non-convex
*world* mesh of a jointed scene replaced by its parts (the original geom kept, not colliding), which
the MuJoCo checker's collision model is built from. The robot's own link meshes stay convex
hulls (a hull contains its mesh: conservative, never a missed contact).

CoACD runs in a child process under a time cap (``TIME_LIMIT``, ``$PATHMOD_COACD_SECONDS``): its
C++ cannot be interrupted in process, and on some meshes it runs for minutes (220 s on the Jaco's
1000-face base with merging). A mesh it does not decompose (out of time, failed, over
``MAX_FACES`` faces, CoACD not installed) is said so (``WorldMesh.left``): the scene then
defaults to FCL's exact triangles (``Scene`` ``_default_checker``), not to the mesh's hull, which
would be solid, and the verdict's line names the limit of that check (``verdict_caveat``). A time
out is cached like parts (for that cap), so the next load does not wait again.

The parts are computed once per mesh and cached (``pathmod.cache``, key: the vertices, faces,
the parameters here and CoACD's version), together with how far they are from the mesh
(``deviation``): ``short`` (the largest distance from a point of the mesh's surface to the parts:
material the checker cannot see) and ``excess`` (the largest distance from a point of the parts'
surface outside the mesh to the mesh: space the checker treats as solid), and the parts' volume
over the mesh's (Monte Carlo, union: overlaps are not counted twice).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass

import numpy as np

from .cache import cache_dir

#: CoACD's concavity threshold (its default) and seed: the same mesh gives the same parts
THRESHOLD = 0.05
SEED = 0
#: meshes with more faces are not given to CoACD (it would take minutes): the scene line says so
MAX_FACES = 5000
#: seconds CoACD may take on one mesh (``$PATHMOD_COACD_SECONDS`` overrides it; a bin takes 4.7 s)
TIME_LIMIT = 60.0
#: surface samples for ``deviation``
SAMPLES = 4000
_VERSION = "convex-v1 merge=False"


@dataclass(frozen=True)
class Decomposition:
    parts: tuple  # ((verts (n, 3), faces (k, 3)), ...) in the mesh's frame
    short: float  # see the module docstring
    excess: float
    volume_ratio: float
    seconds: float  # what CoACD took the first time (0 for none)

    def text(self, name: str) -> str:
        return (f"world mesh {name}: {len(self.parts)} convex parts (CoACD), up to {self.short * 1000:.1f} mm short "
                f"of it and {self.excess * 1000:.1f} mm beyond it, volume {self.volume_ratio:.3f}x")


def _coacd():
    try:
        import coacd
    except ImportError:
        return None
    return coacd


class Undecomposed(Exception):
    """CoACD gave no parts for a mesh (out of time, or it failed): the message says which."""


def time_limit() -> float:
    """CoACD's time cap per mesh, in seconds (``$PATHMOD_COACD_SECONDS``, else ``TIME_LIMIT``)."""
    raw = os.environ.get("PATHMOD_COACD_SECONDS")
    if raw is None:
        return TIME_LIMIT
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not v > 0:
        raise ValueError(f"PATHMOD_COACD_SECONDS must be a positive number of seconds, not {raw!r}")
    return v


def _key(v: np.ndarray, f: np.ndarray, version: str) -> str:
    h = hashlib.sha256(f"{_VERSION} {THRESHOLD} {SEED} {SAMPLES} coacd {version}".encode())
    h.update(np.ascontiguousarray(v, np.float64).tobytes())
    h.update(np.ascontiguousarray(f, np.int64).tobytes())
    return h.hexdigest()[:32]


def _load(path: str) -> Decomposition | None:
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            parts = tuple((z[f"v{i}"], z[f"f{i}"]) for i in range(meta["n"]))
        return Decomposition(parts, meta["short"], meta["excess"], meta["volume_ratio"], meta["seconds"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # corrupt (CRC-32): decompose again
        return None


def _store(path: str, d: Decomposition) -> None:
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.npz"
        arrays = {f"v{i}": v for i, (v, _) in enumerate(d.parts)} | {f"f{i}": f for i, (_, f) in enumerate(d.parts)}
        meta = {"n": len(d.parts), "short": d.short, "excess": d.excess, "volume_ratio": d.volume_ratio,
                "seconds": d.seconds}
        np.savez(tmp, meta=json.dumps(meta), **arrays)
        os.replace(tmp, path)  # atomic: a concurrent reader never sees half a file
    except OSError:
        pass  # a read-only cache costs time, not correctness


def decompose(verts, faces, limit: float | None = None) -> Decomposition | None:
    """Convex parts of a mesh (cached), or None when CoACD is not installed; ``Undecomposed``
    when CoACD did not finish within ``limit`` seconds (default ``time_limit()``) or failed."""
    coacd = _coacd()
    if coacd is None:
        return None
    limit = time_limit() if limit is None else float(limit)
    v = np.asarray(verts, float).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    key = _key(v, f, getattr(coacd, "__version__", "?"))
    path = os.path.join(cache_dir("convex"), key + ".npz")
    hit = _load(path)
    if hit is not None:
        return hit
    # an earlier time out at this cap (or a larger one): not waited for again
    timed_out = os.path.join(cache_dir("convex"), key + ".timeout")
    try:
        with open(timed_out) as fh:
            was = float(fh.read())
        if was >= limit:
            raise Undecomposed(f"CoACD did not finish within {was:g} s in an earlier run, "
                               "PATHMOD_COACD_SECONDS gives it longer")
    except (OSError, ValueError):
        pass
    import tempfile
    import time
    with tempfile.TemporaryDirectory(prefix="pathmod-coacd-") as tmp:
        src, out = os.path.join(tmp, "mesh.npz"), os.path.join(tmp, "parts.npz")
        np.savez(src, v=v, f=f)
        # the checkout first on the child's path, so that it runs this module (installed or not)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
        t0 = time.perf_counter()
        try:
            r = subprocess.run([sys.executable, "-m", "pathmod.convex", src, out], capture_output=True, text=True,
                               timeout=limit, env=env)
        except subprocess.TimeoutExpired:  # subprocess.run has killed it
            try:
                os.makedirs(os.path.dirname(timed_out), exist_ok=True)
                with open(timed_out, "w") as fh:
                    fh.write(f"{limit:g}")
            except OSError:
                pass
            raise Undecomposed(f"CoACD did not finish within {limit:g} s, PATHMOD_COACD_SECONDS gives it longer") \
                from None
        seconds = time.perf_counter() - t0
        if r.returncode != 0 or not os.path.exists(out):
            last = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[-1]
            raise Undecomposed(f"CoACD failed: {last[:200]}")
        with np.load(out) as z:
            parts = tuple((z[f"v{i}"], z[f"f{i}"]) for i in range(int(z["n"])))
    dev = deviation(v, f, parts)
    d = Decomposition(parts, dev["short"], dev["excess"], dev["volume_ratio"], seconds)
    _store(path, d)
    return d


def _run(src: str, out: str) -> None:
    """The child's work (``python -m pathmod.convex MESH.npz PARTS.npz``): CoACD on the mesh."""
    coacd = _coacd()
    with np.load(src) as z:
        v, f = z["v"], z["f"]
    coacd.set_log_level("error")
    # merge off: 4.7 s instead of 12 s on a bin, 14 parts instead of 8, the same 0.05 mm off it
    raw = coacd.run_coacd(coacd.Mesh(v, f), threshold=THRESHOLD, seed=SEED, merge=False)
    arrays = {}
    for i, (pv, pf) in enumerate(raw):
        arrays[f"v{i}"], arrays[f"f{i}"] = np.asarray(pv, float), np.asarray(pf, np.int64)
    np.savez(out + ".tmp.npz", n=len(raw), **arrays)
    os.replace(out + ".tmp.npz", out)


# --- how far the parts are from the mesh ---------------------------------------------
def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Distance from each point (n, 3) to the nearest of the triangles (k, 3, 3): (n,)."""
    out = np.full(len(p), np.inf)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    for s in range(0, len(p), 256):
        q = p[s:s + 256, None, :]  # (m, 1, 3) against (k, 3)
        out[s:s + 256] = np.sqrt(np.min(_sq_dist(q, a, b, c), axis=1))
    return out


def _sq_dist(p, a, b, c):
    """Squared distance from points p (m, 1, 3) to triangles abc (k, 3) (Ericson, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ijk,jk->ij", ap, ab), np.einsum("ijk,jk->ij", ap, ac)
    bp = p - b
    d3, d4 = np.einsum("ijk,jk->ij", bp, ab), np.einsum("ijk,jk->ij", bp, ac)
    cp = p - c
    d5, d6 = np.einsum("ijk,jk->ij", cp, ab), np.einsum("ijk,jk->ij", cp, ac)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        # the regions, most specific last (vertex, then edge, else the face)
        wab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        wac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        wbc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    A, B, C = a[None], b[None], c[None]
    x = A + v[..., None] * ab[None] + w[..., None] * ac[None]
    e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    x = np.where(e_bc[..., None], B + wbc[..., None] * (C - B), x)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    x = np.where(e_ac[..., None], A + wac[..., None] * ac[None], x)
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    x = np.where(e_ab[..., None], A + wab[..., None] * ab[None], x)
    x = np.where(((d6 >= 0) & (d5 <= d6))[..., None], C, x)
    x = np.where(((d3 >= 0) & (d4 <= d3))[..., None], B, x)
    x = np.where(((d1 <= 0) & (d2 <= 0))[..., None], A, x)
    return np.sum((p - x) ** 2, axis=-1)


def _sample_surface(v, f, n, rng) -> np.ndarray:
    tri = v[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    fi = rng.choice(len(f), n, p=area / area.sum())
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[fi]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


def _inside_mesh(v, f, pts) -> np.ndarray:
    """Inside a closed mesh: the parity of ray crossings along +x (a slightly tilted ray, so no
    ray runs along an edge)."""
    d = np.array([1.0, 1e-3, 2e-3])
    d /= np.linalg.norm(d)
    tri = v[f]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-15
    e1, e2, h, det, t0 = e1[ok], e2[ok], h[ok], det[ok], tri[ok, 0]
    out = np.zeros(len(pts), bool)
    for i, p in enumerate(pts):
        s = p - t0
        u = np.einsum("ij,ij->i", s, h) / det
        qv = np.cross(s, e1)
        w = (qv @ d) / det
        t = np.einsum("ij,ij->i", e2, qv) / det
        out[i] = np.count_nonzero((u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)) % 2 == 1
    return out


def _hull_planes(pv: np.ndarray, pf: np.ndarray) -> np.ndarray:
    """(k, 4) planes ``n . x + d <= 0`` inside, of a convex part from its own faces (CoACD's parts
    are hulls), oriented away from its centroid (no scipy needed)."""
    tri = pv[pf]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12 * max(float(np.ptp(pv, axis=0).max()), 1e-12) ** 2
    n, a = n[ok] / norm[ok, None], tri[ok, 0]
    flip = np.einsum("ij,ij->i", n, pv.mean(axis=0) - a) > 0
    n[flip] = -n[flip]
    return np.hstack([n, -np.einsum("ij,ij->i", n, a)[:, None]])


def deviation(v, f, parts, samples: int = SAMPLES) -> dict:
    """How far ``parts`` are from the mesh ``v, f`` (see the module docstring), seeded."""
    rng = np.random.default_rng(0)
    v, f = np.asarray(v, float), np.asarray(f, np.int64)
    scale = float(np.ptp(v, axis=0).max())
    planes = [_hull_planes(np.asarray(pv, float), np.asarray(pf)) for pv, pf in parts]
    inside_part = lambda x: np.any([np.all(x @ e[:, :3].T + e[:, 3] <= 1e-9 * scale, axis=1)  # noqa: E731
                                    for e in planes], axis=0)
    # short: the mesh's surface points no part contains, and their distance to the parts
    pts = _sample_surface(v, f, samples, rng)
    out = ~inside_part(pts)
    tris = np.concatenate([pv[pf] for pv, pf in parts])
    short = float(point_triangle_distance(pts[out], tris).max()) if out.any() else 0.0
    # excess: the parts' surface points outside the mesh, and their distance to the mesh
    allv = np.concatenate([pv[pf] for pv, pf in parts])
    area = np.linalg.norm(np.cross(allv[:, 1] - allv[:, 0], allv[:, 2] - allv[:, 0]), axis=1)
    k = np.arange(len(allv))
    q = _sample_surface(allv.reshape(-1, 3), k[:, None] * 3 + np.arange(3), samples, rng) if area.sum() > 0 else \
        np.zeros((0, 3))
    outside = q[~_inside_mesh(v, f, q)]
    excess = float(point_triangle_distance(outside, v[f]).max()) if len(outside) else 0.0
    # volumes, by points in the box around both
    lo, hi = np.minimum(v.min(0), allv.reshape(-1, 3).min(0)), np.maximum(v.max(0), allv.reshape(-1, 3).max(0))
    box = lo + rng.random((samples, 3)) * (hi - lo)
    in_mesh, in_parts = _inside_mesh(v, f, box), inside_part(box)
    ratio = float(in_parts.sum() / max(1, in_mesh.sum()))
    return {"short": short, "excess": excess, "volume_ratio": ratio}


# --- the scene's model with the parts --------------------------------------------------
#: a world mesh whose convex hull is more than this many times its volume is decomposed (a bin
#: 4.8x, a shelf more); nearly convex ones (a robot's base: 1.1-1.8x on the Jaco and the FR3)
#: stay hulls, a little larger than the mesh: conservative
HULL_RATIO = 2.0


@dataclass(frozen=True)
class WorldMesh:
    geom: int
    name: str
    faces: int
    hull_ratio: float  # the hull's volume over the mesh's (inf: an open mesh, no volume)
    #: why a mesh far from convex got no parts ("": it did, or needs none)
    left: str = ""

    @property
    def far(self) -> bool:
        """Far from convex: its hull would be solid where the mesh is not."""
        return self.hull_ratio > HULL_RATIO

    @property
    def decompose(self) -> bool:
        return self.far and self.faces <= MAX_FACES


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _robot_bodies(scene) -> set[int]:
    """The agent's bodies and the bodies it hangs from (a fixed base is the robot's, not the cell's)."""
    m = scene.model
    out = set(np.asarray(scene.agent_bodies).tolist())
    for b in list(out):
        p = int(m.body_parentid[b])
        while p > 0:
            out.add(p)
            p = int(m.body_parentid[p])
    return out


def world_meshes(scene) -> list[WorldMesh]:
    """The colliding, non-convex meshes of the world (``meshes.mesh_is_convex``), outside the
    robot (its links and the bodies it hangs from)."""
    import mujoco
    from .meshes import hull_faces, mesh_is_convex
    m = scene.model
    robot = _robot_bodies(scene)
    out = []
    for g in range(m.ngeom):
        if (int(m.geom_bodyid[g]) in robot or int(m.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH)
                or not (m.geom_contype[g] or m.geom_conaffinity[g])):
            continue
        mid = int(m.geom_dataid[g])
        if mesh_is_convex(m, mid):
            continue
        va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        v = np.asarray(m.mesh_vert[va:va + vn], float)
        vol = abs(_volume(v, np.asarray(m.mesh_face[fa:fa + fn], np.int64)))
        hull = hull_faces(m, mid)
        hv = abs(_volume(v, hull)) if hull is not None else 0.0  # the hull's ids are the mesh's own
        ratio = hv / vol if vol > 1e-12 * max(hv, 1e-30) else float("inf")
        out.append(WorldMesh(g, m.geom(g).name or f"geom #{g}", fn, ratio))
    return out


@dataclass(frozen=True)
class Decomposed:
    """``decomposition(scene)``: the scene's model with the world meshes far from convex as
    convex parts (``spec`` and ``model`` None when none got parts), the parts by geom name, the
    world meshes left as hulls (nearly convex ones, and those far from convex CoACD gave no parts:
    ``left`` says why; ``undecomposed`` lists these), and how to find the replaced geoms
    (``switch_off``)."""
    spec: object
    model: object
    parts: dict
    hulls: list
    originals: list

    @property
    def undecomposed(self) -> list:
        return [w for w in self.hulls if w.left]

    def as_tuple(self):
        """``decomposed_model``'s answer."""
        return None if self.model is None else (self.spec, self.model, self.parts, self.hulls, self.originals)


def decomposition(scene) -> Decomposed | None:
    """Every colliding world mesh far from convex (``WorldMesh.far``) as convex parts (CoACD,
    under its time cap); None when the world has no mesh far from convex."""
    import mujoco
    meshes = world_meshes(scene)
    far = [w for w in meshes if w.far]
    if not far:
        return None
    m = scene.model
    spec = scene.spec()
    done, hulls, originals = {}, [w for w in meshes if not w.far], []
    for w in far:
        if w.faces > MAX_FACES:
            hulls.append(dataclasses.replace(w, left=f"{w.faces} faces, over the {MAX_FACES} CoACD is given"))
            continue
        g = w.geom
        mid = int(m.geom_dataid[g])
        va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        try:
            d = decompose(m.mesh_vert[va:va + vn], m.mesh_face[fa:fa + fn])
        except Undecomposed as e:
            hulls.append(dataclasses.replace(w, left=str(e)))
            continue
        if d is None:
            hulls.append(dataclasses.replace(w, left="CoACD is not installed (pip install coacd)"))
            continue
        done[w.name] = d
        # by the compiled body, not the spec's geom list: a URDF's fixed links are fused into
        # their parent when compiling, so the spec lists geoms in another order than the model
        b = int(m.geom_bodyid[g])
        body = spec.worldbody if b == 0 else spec.body(m.body(b).name)
        for i, (pv, pf) in enumerate(d.parts):
            mesh = spec.add_mesh(name=f"pathmod_part_{g}_{i}")
            mesh.uservert, mesh.userface = np.asarray(pv, float).ravel().tolist(), np.asarray(pf).ravel().tolist()
            # the vertices are in the compiled mesh's frame, which the compiled pos/quat place
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh.name, pos=m.geom_pos[g].copy(),
                          quat=m.geom_quat[g].copy(), contype=int(m.geom_contype[g]),
                          conaffinity=int(m.geom_conaffinity[g]), group=int(m.geom_group[g]),
                          condim=int(m.geom_condim[g]), priority=int(m.geom_priority[g]))
        originals.append((b, m.mesh(mid).name, m.geom_pos[g].copy(), m.geom_quat[g].copy()))
    if not done:
        return Decomposed(None, None, {}, hulls, [])
    try:
        model = spec.compile()
    except Exception as e:  # a part MuJoCo will not compile: the hulls, said why
        why = f"its parts did not compile: {str(e).splitlines()[0][:120] if str(e) else type(e).__name__}"
        left = [dataclasses.replace(w, left=why) for w in far if w.name in done]
        return Decomposed(None, None, {}, hulls + left, [])
    switch_off(model, originals)
    return Decomposed(spec, model, done, hulls, originals)


def decomposed_model(scene):
    """(spec, model, {geom name: Decomposition}, [WorldMesh left as hulls], originals) with every
    colliding world mesh far from convex as convex parts (``decomposition``); None when there is
    none to replace or none got parts (the hulls are then named as such). ``originals``: how to
    find the replaced geoms in a model compiled from ``spec`` (they stay, for drawing, and
    ``switch_off`` makes them non-colliding there)."""
    d = decomposition(scene)
    return None if d is None else d.as_tuple()


def switch_off(model, originals) -> None:
    """Make the replaced meshes of ``decomposed_model`` non-colliding in ``model`` (compiled from
    its spec), found by body, mesh and placement."""
    for b, mesh, pos, quat in originals:
        mid = model.mesh(mesh).id
        for g in np.flatnonzero((model.geom_bodyid == b) & (model.geom_dataid == mid)):
            if np.allclose(model.geom_pos[g], pos) and np.allclose(model.geom_quat[g], quat):
                model.geom_contype[g] = model.geom_conaffinity[g] = 0


if __name__ == "__main__":  # the child ``decompose`` runs CoACD in (its time cap)
    _run(sys.argv[1], sys.argv[2])
