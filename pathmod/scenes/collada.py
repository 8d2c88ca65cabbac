"""A fast COLLADA triangle reader, and the converted-mesh cache.

(About 440 lines: the text pre-pass, the parse and the scene graph share the reader's
conventions and one measured cost; split them and each would restate them.)

OMPL.app problems ship their meshes as COLLADA (SketchUp exports: hundreds of ``<geometry>``
elements, placed by ``<node>`` matrices, every face written twice with its own vertices). Reading
a 10^5-triangle file with pycollada through trimesh took about 1 s, most of it building Python
objects and merging vertices twice; the numbers themselves are a few long ``<float_array>`` and
``<p>`` texts that numpy parses in milliseconds. ``read_collada`` does only that:

- ``<geometry><mesh>``: the POSITION source of ``<vertices>`` and the VERTEX input of each
  ``<triangles>``, ``<polylist>`` (fans, as pycollada triangulates) and ``<polygons>`` (no holes);
  ``<lines>`` and other primitives carry no triangles and are skipped;
- the scene graph of ``<scene><instance_visual_scene>``: ``<node>`` transforms (``matrix``,
  ``translate``, ``rotate``, ``scale``, composed in document order, as pycollada does),
  ``<instance_geometry>``, ``<instance_node>`` (``<library_nodes>``) and child nodes. Without a
  scene, every geometry is taken untransformed;
- ``<unit>`` and ``<up_axis>`` are not applied (trimesh does not apply them to vertices either,
  and the OMPL.app conventions in ``ompl_app`` were checked on trimesh's reading).

Anything else (``<ph>`` holes, ``<tristrips>``) raises ``Unsupported``; ``read_mesh_file`` then
falls back to trimesh. ``tests/test_ompl_app.py`` compares both readers on the shipped problems.

``cached_mesh(path, convert)``: the result of ``convert(path)`` stored as ``.npz`` in the cache
(``pathmod.cache``), keyed by the file's content hash, so loading the same scene again (every
service worker) reads two arrays instead of parsing text.
"""

from __future__ import annotations

import hashlib
import math
import re
import warnings
import xml.etree.ElementTree as ET
from typing import Callable

import numpy as np

from ..cache import code_key, file_digest, load_arrays, store_arrays


class Unsupported(ValueError):
    """A COLLADA construct this reader does not handle (the caller falls back to trimesh)."""


def _numbers(text: str | None, dtype) -> np.ndarray:
    if not text or not text.strip():
        return np.zeros(0, dtype)
    # numpy's text parser: about 6x faster than str.split for indices; a malformed number is an
    # error (numpy only warns, and stops reading there)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            raise ValueError(f"malformed number list: {text.strip()[:60]!r}...") from None


def _strip_ns(root) -> None:
    for el in root.iter():
        if isinstance(el.tag, str) and el.tag[0] == "{":
            el.tag = el.tag.split("}", 1)[1]


#: the root's default namespace declaration (COLLADA's schema), dropped from the text before
#: parsing: the same tree as stripping every tag's namespace after, without a Python loop over
#: every element (34 000 on alpha-1.5)
_ROOT_XMLNS = re.compile(rb"(<COLLADA\b[^>]*?)\sxmlns\s*=\s*(\"[^\"]*\"|'[^']*')")


#: the primitives that hold triangles (a <mesh> with none of them is only edges: lines,
#: linestrips), and comments and CDATA (where markup-like text could hide)
_FACE_OR_HIDDEN = re.compile(rb"<(?:tri(?:angles|strips|fans)|pol(?:ylist|ygons))[\s/>]|<!--|<!\[CDATA\[")
_ID = re.compile(rb"""\sid\s*=\s*(?:"([^"]*)"|'([^']*)')""")
_URL = re.compile(rb"""\surl\s*=\s*(?:"#([^"]*)"|'#([^']*)')""")


def _tag_at(data: bytes, i: int, tag: bytes) -> bool:
    """``data[i:]`` opens element ``tag`` (not one whose name only starts with it)."""
    j = i + len(tag)
    return data.startswith(tag, i) and j < len(data) and data[j] in b" \t\r\n/>"


def _drop_edge_geometries(data: bytes) -> tuple[bytes, set[str]]:
    """The document without its edge-only geometries and their instances, and those geometries'
    ids. Why: SketchUp exports write every edge as a <geometry> of <lines>, which carry no
    triangles (``read_collada`` skips them): on alpha-1.5 they are 1 777 of 1 778 geometries and,
    with their 1 777 <instance_geometry> elements, 2.6 of the file's 3.2 MB, which the XML parser
    would otherwise build into elements. Only a <geometry> whose <mesh> names no face primitive
    is dropped, found by byte search; a document with comments or CDATA (where such text could
    hide) is returned whole."""
    import bisect
    faces = []  # where each face primitive starts (one pass over the document)
    for m in _FACE_OR_HIDDEN.finditer(data):
        if data[m.start() + 1] == ord("!"):
            return data, set()
        faces.append(m.start())
    out, dropped, pos = [], set(), 0
    i = data.find(b"<geometry")
    while i >= 0:
        if not _tag_at(data, i, b"<geometry"):
            i = data.find(b"<geometry", i + 1)
            continue
        end = data.find(b"</geometry>", i)
        if end < 0:
            return data, set()  # malformed: the parser says so
        end += len(b"</geometry>")
        m = _ID.search(data, i, data.find(b">", i) + 1)  # bounded searches: no copy of the block
        k = bisect.bisect_left(faces, i)
        if m and (k == len(faces) or faces[k] >= end) and data.find(b"<mesh", i, end) >= 0:
            out.append(data[pos:i])
            dropped.add((m.group(1) or m.group(2) or b"").decode())
            pos = end
        i = data.find(b"<geometry", end)
    if not dropped:
        return data, dropped
    out.append(data[pos:])
    data, out, pos = b"".join(out), [], 0
    # their instances: each emits nothing (a geometry without triangles)
    i = data.find(b"<instance_geometry")
    while i >= 0:
        close = data.find(b">", i)
        if close < 0:
            return data, dropped
        m = _URL.search(data, i, close + 1)
        if data[close - 1:close] == b"/":
            end = close + 1
        else:
            end = data.find(b"</instance_geometry>", close)
            end = -1 if end < 0 else end + len(b"</instance_geometry>")
        if end > 0 and m and (m.group(1) or m.group(2) or b"").decode() in dropped:
            out.append(data[pos:i])
            pos = end
        i = data.find(b"<instance_geometry", max(end, close))
    out.append(data[pos:])
    return b"".join(out), dropped


def _parse(path: str, drop_edges: bool = False):
    """The document's root element, namespaces stripped. lxml when installed (the ``mesh`` extra:
    pycollada's dependency), about 4x faster than ElementTree on alpha-1.5's 3.2 MB (43 against
    200 ms CPU here); comments, processing instructions and entities are not kept; ElementTree
    otherwise. ``drop_edges``: (root, the ids of the edge-only geometries left out,
    ``_drop_edge_geometries``)."""
    with open(path, "rb") as f:
        data = f.read()
    dropped: set[str] = set()
    if drop_edges:
        data, dropped = _drop_edge_geometries(data)
    head = _ROOT_XMLNS.sub(rb"\1", data[:4096], count=1)
    data = head + data[4096:]
    try:
        from lxml import etree
    except ImportError:
        etree = None
    if etree is not None:
        parser = etree.XMLParser(remove_comments=True, remove_pis=True, resolve_entities=False, no_network=True,
                                 huge_tree=True)
        try:
            root = etree.fromstring(data, parser)
        except etree.XMLSyntaxError as e:
            raise ValueError(f"not valid XML: {e}") from None
    else:
        try:
            root = ET.fromstring(data)
        except ET.ParseError as e:
            raise ValueError(f"not valid XML: {e}") from None
    if b"xmlns" in data:
        _strip_ns(root)  # other namespace declarations (prefixed, or again below the root)
    return (root, dropped) if drop_edges else root


def _ref(url: str | None) -> str:
    if not url or not url.startswith("#"):
        raise Unsupported(f"external or missing reference {url!r}")
    return url[1:]


def _positions(mesh, sources: dict) -> "Callable[[str], np.ndarray]":
    """A resolver: a <vertices> id (its POSITION input) or a source id -> N x 3 array, parsed on
    first use only (alpha-1.5's 1 781 geometries of <lines> are never parsed)."""
    cache: dict[str, np.ndarray] = {}
    vertices = {vs.get("id"): vs for vs in mesh.findall("vertices")}

    def source(sid: str) -> np.ndarray:
        if sid not in cache:
            s = sources.get(sid)
            if s is None:
                raise Unsupported(f"source #{sid} not found")
            fa = s.find("float_array")
            acc = s.find("technique_common/accessor")
            stride = int(acc.get("stride", "3")) if acc is not None else 3
            data = _numbers(fa.text if fa is not None else "", float)
            if stride < 3 or len(data) % stride:
                raise Unsupported(f"source #{sid}: stride {stride} for {len(data)} numbers")
            # float32, as pycollada reads them (and MuJoCo stores them): the same triangles as
            # trimesh's reading, bit for bit
            cache[sid] = data.reshape(-1, stride)[:, :3].astype(np.float32).astype(float)
        return cache[sid]

    def resolve(key: str) -> np.ndarray:
        vs = vertices.get(key)
        if vs is None:
            return source(key)
        for inp in vs.findall("input"):
            if inp.get("semantic") == "POSITION":
                return source(_ref(inp.get("source")))
        raise Unsupported(f"<vertices> #{key} has no POSITION input")

    return resolve


def _primitive_triangles(prim, positions) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices, triangles) of one primitive, or None when it has no triangles (lines)."""
    tag = prim.tag
    if tag in ("lines", "linestrips"):
        return None
    if tag not in ("triangles", "polylist", "polygons"):
        raise Unsupported(f"<{tag}> primitives")
    inputs = prim.findall("input")
    stride = 1 + max((int(i.get("offset", "0")) for i in inputs), default=0)
    vin = [i for i in inputs if i.get("semantic") == "VERTEX"]
    if not vin:
        return None
    off = int(vin[0].get("offset", "0"))
    key = _ref(vin[0].get("source"))
    verts = positions(key)
    if tag == "polygons":
        if prim.find("ph") is not None:
            raise Unsupported("<polygons> with holes")
        polys = [_numbers(p.text, np.int64)[off::stride] for p in prim.findall("p")]
        counts = np.array([len(p) for p in polys], np.int64)
        idx = np.concatenate(polys) if polys else np.zeros(0, np.int64)
    else:
        ps = prim.findall("p")
        idx = _numbers(" ".join(p.text or "" for p in ps), np.int64)
        if len(idx) % stride:
            raise ValueError(f"<{tag}>: {len(idx)} indices for {stride} inputs")
        idx = idx[off::stride]
        if tag == "triangles":
            counts = None
        else:
            counts = _numbers(prim.findtext("vcount"), np.int64)
    if counts is None:
        if len(idx) % 3:
            raise ValueError("<triangles> index count is not a multiple of 3")
        tris = idx.reshape(-1, 3)
    else:  # fans around each polygon's first vertex
        if counts.sum() != len(idx):
            raise ValueError(f"<{tag}>: vcount does not match the indices")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        n_tri = np.maximum(counts - 2, 0)
        first = np.repeat(starts, n_tri)
        k = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
        tris = np.stack([idx[first], idx[first + k + 1], idx[first + k + 2]], axis=1)
    if len(tris) and (tris.min() < 0 or tris.max() >= len(verts)):
        raise ValueError("a triangle index is out of range")
    return verts, tris


def _node_matrix(node: ET.Element) -> np.ndarray:
    # float32 within a node, as pycollada composes it: the same numbers as trimesh's reading
    f32 = np.float32
    m = np.eye(4, dtype=f32)
    for el in node:
        t = el.tag
        if t == "matrix":
            m = m @ _numbers(el.text, f32).reshape(4, 4)
        elif t == "translate":
            tr = np.eye(4, dtype=f32)
            tr[:3, 3] = _numbers(el.text, f32)[:3]
            m = m @ tr
        elif t == "scale":
            m = m @ np.diag(np.concatenate([_numbers(el.text, f32)[:3], [1.0]]).astype(f32))
        elif t == "rotate":
            x, y, z, deg = _numbers(el.text, float)[:4]
            a = np.array([x, y, z]) / (np.linalg.norm([x, y, z]) or 1.0)
            th = math.radians(deg)
            K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            r = np.eye(4)
            r[:3, :3] = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K
            m = m @ r.astype(f32)
        elif t in ("lookat", "skew"):
            raise Unsupported(f"<{t}> transforms")
    return m.astype(float)


def read_collada(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a COLLADA file with its scene graph applied: (vertices N x 3, faces M x 3).

    Vertices are not merged (each primitive keeps its own); see the module docstring."""
    root, edges_only = _parse(path, drop_edges=True)
    if root.tag != "COLLADA":
        raise ValueError(f"not COLLADA (root element <{root.tag}>)")
    geoms: dict[str, ET.Element] = {g.get("id"): g for g in root.iterfind("library_geometries/geometry")}
    lib_nodes = {n.get("id"): n for n in root.iterfind("library_nodes//node") if n.get("id")}
    parsed: dict[str, list] = {}

    def geometry(gid: str) -> list:
        if gid not in parsed:
            if gid in edges_only and gid not in geoms:
                return []  # dropped before parsing: no triangles
            g = geoms.get(gid)
            if g is None:
                raise Unsupported(f"geometry #{gid} not found")
            mesh = g.find("mesh")
            if mesh is None:
                raise Unsupported(f"geometry #{gid} is not a <mesh>")
            prims = [p for p in mesh if p.tag not in ("source", "vertices", "extra")]
            parts = []
            if any(p.tag not in ("lines", "linestrips") for p in prims):  # not only edges (SketchUp's)
                pos = _positions(mesh, {s.get("id"): s for s in mesh.findall("source")})
                for prim in prims:
                    got = _primitive_triangles(prim, pos)
                    if got is not None and len(got[1]):
                        parts.append(got)
            parsed[gid] = parts
        return parsed[gid]

    out_v, out_f, n = [], [], 0

    def emit(parts, m: np.ndarray):
        nonlocal n
        for verts, tris in parts:
            if np.bincount(tris.ravel(), minlength=len(verts)).all():
                v, t = verts, tris  # uses every vertex (SketchUp's layout): no re-indexing
            else:  # only the vertices this primitive uses (a source shared between primitives)
                used, inv = np.unique(tris, return_inverse=True)
                v, t = verts[used], inv.reshape(-1, 3)
            out_v.append(v @ m[:3, :3].T + m[:3, 3])
            out_f.append(t + n)
            n += len(v)

    def walk(node: ET.Element, parent: np.ndarray, depth: int = 0):
        if depth > 64:
            raise Unsupported("node hierarchy deeper than 64 (a cycle?)")
        m = parent @ _node_matrix(node)
        for el in node:
            if el.tag == "instance_geometry":
                emit(geometry(_ref(el.get("url"))), m)
            elif el.tag == "instance_node":
                target = lib_nodes.get(_ref(el.get("url")))
                if target is None:
                    raise Unsupported(f"node {el.get('url')} not found")
                walk(target, m, depth + 1)
            elif el.tag == "node":
                walk(el, m, depth + 1)

    inst = root.find("scene/instance_visual_scene")
    scenes = {s.get("id"): s for s in root.iterfind("library_visual_scenes/visual_scene")}
    if inst is not None and _ref(inst.get("url")) in scenes:
        for node in scenes[_ref(inst.get("url"))].findall("node"):
            walk(node, np.eye(4))
    else:
        for gid in geoms:
            emit(geometry(gid), np.eye(4))
    if not out_f:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(out_v), np.concatenate(out_f).astype(np.int64)


def _trimesh_read(path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        import trimesh
    except ImportError:
        raise ImportError("this mesh needs trimesh to read: pip install 'pathmod[mesh]'") from None
    mesh = trimesh.load(path, force="mesh", process=False)
    if not hasattr(mesh, "faces"):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


def read_mesh_file(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a mesh file: COLLADA by ``read_collada`` (trimesh for what it does
    not handle), any other format by trimesh."""
    if path.lower().endswith(".dae"):
        try:
            return read_collada(path)
        except Unsupported:
            pass
    return _trimesh_read(path)


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of each distinct row's first occurrence, in first-occurrence order; each row's
    group id into that list) for an integer N x k array: ``np.unique(axis=0)`` without its
    row-as-bytes sort, about 5x faster on 10^5 rows."""
    if len(a) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.lexsort(a.T[::-1])
    s = a[order]
    new = np.concatenate([[True], np.any(s[1:] != s[:-1], axis=1)])
    group = np.cumsum(new) - 1
    first = order[new]  # lexsort is stable: a group's first sorted row is its earliest
    rank = np.empty_like(first)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))  # groups in first-occurrence order
    inv = np.empty(len(a), np.int64)
    inv[order] = rank[group]
    return np.sort(first), inv


def merge_vertices(v: np.ndarray, f: np.ndarray, digits: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Vertices equal to ``digits`` decimals merged (trimesh's rule), faces re-indexed."""
    if len(v) == 0:
        return v, f
    first, inv = unique_rows(np.round(v * 10.0 ** digits).astype(np.int64))
    return v[first], inv[f]


_CACHE_VERSION = b"mesh-v2"


def _mesh_ok(a: dict) -> bool:
    v, f = a["v"], a["f"]
    return (v.ndim == 2 and v.shape[1] == 3 and v.dtype == np.float64 and f.ndim == 2 and f.shape[1] == 3
            and f.dtype == np.int64 and (len(f) == 0 or (f.min() >= 0 and f.max() < len(v)))
            and bool(np.isfinite(v).all()))


def cached_mesh(path: str, convert: Callable[[str], tuple[np.ndarray, np.ndarray]], tag: str = "",
                cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``convert(path)``, stored in the cache keyed by the file's content, ``tag`` (what ``convert``
    does) and the source of this module and ``convert``'s, read back on the next call
    (``pathmod.cache``: an unreadable or corrupt entry is converted again)."""
    if not cache:
        return convert(path)
    mods = tuple(dict.fromkeys((__name__, getattr(convert, "__module__", None) or __name__)))
    h = hashlib.sha256(_CACHE_VERSION + code_key(*mods) + tag.encode() + b"\0")
    key = file_digest(path, h).hexdigest()[:32]
    hit = load_arrays("meshes", key, ("v", "f"), _mesh_ok)
    if hit is not None:
        return hit["v"], hit["f"]
    v, f = convert(path)
    v, f = np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64)
    store_arrays("meshes", key, v=v, f=f)
    return v, f
