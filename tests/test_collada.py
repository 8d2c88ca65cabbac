"""The numpy COLLADA reader (pathmod.scenes.collada) against pycollada/trimesh, and the mesh cache."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pathmod.scene import SceneError
from pathmod.scenes import collada
from pathmod.scenes.collada import Unsupported, read_collada, read_mesh_file, unique_rows
from pathmod.scenes.ompl_app import read_mesh

pytest.importorskip("trimesh")
pytest.importorskip("collada")


def _triangles(v, f) -> np.ndarray:
    """Triangles as sorted rows of 9 coordinates: compare meshes whatever their vertex order."""
    t = np.asarray(v, float)[np.asarray(f)].reshape(len(f), 9)
    key = np.round(t, 3) + 0.0  # sorted on rounded keys: float32 noise (and -0) cannot reorder rows
    return t[np.lexsort(key.T[::-1])]


def _same_as_trimesh(path: str) -> None:
    v, f = read_collada(path)
    tv, tf = collada._trimesh_read(path)
    a, b = _triangles(v, f), _triangles(tv, tf)
    assert a.shape == b.shape
    scale = float(np.ptp(tv, axis=0).max())
    # each triangle (its 9 coordinates, vertex order included) has its own counterpart within
    # float32 rounding: matched by nearest row, not by sorted position (a coordinate on a
    # rounding boundary of the sort key reorders rows: spirelli's 36.4575)
    from scipy.spatial import cKDTree
    for x, y, who in ((a, b, "trimesh's"), (b, a, "ours")):
        dist = cKDTree(y).query(x)[0]
        assert dist.max() <= 3e-7 * scale, f"{path}: a triangle {dist.max()} from any of {who}"


def test_reader_matches_trimesh_on_the_shipped_problems(shared_dir):
    d = os.path.join(shared_dir, "scenes", "ompl_app")
    files = sorted(f for f in os.listdir(d) if f.endswith(".dae"))
    # the meshes every problem there names, whatever problems the folder holds now
    named = set()
    for cfg in (f for f in os.listdir(d) if f.endswith(".cfg")):
        for line in open(os.path.join(d, cfg)):
            key, _, value = line.partition("=")
            if key.strip() in ("robot", "world"):
                named.add(value.strip())
    assert named and named <= set(files), f"meshes named by a .cfg but missing: {sorted(named - set(files))}"
    for f in files:
        _same_as_trimesh(os.path.join(d, f))


def test_reader_matches_trimesh_on_the_synthetic_apartment(tmp_path):
    from benchmarks.support.apartment import write_apartment
    write_apartment(str(tmp_path), triangles=4000)
    for f in ("Apartment_env.dae", "Apartment_robot.dae"):  # node matrices, instance_node, lines
        _same_as_trimesh(str(tmp_path / f))


_DOC = """<?xml version="1.0"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
<library_geometries>
 <geometry id="quad"><mesh>
  <source id="qp"><float_array id="qpa" count="15">0 0 0 2 0 0 2 1 0 0 1 0 1 1.5 0</float_array>
   <technique_common><accessor source="#qpa" count="5" stride="3"><param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/></accessor></technique_common></source>
  <source id="qn"><float_array id="qna" count="3">0 0 1</float_array>
   <technique_common><accessor source="#qna" count="1" stride="3"><param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/></accessor></technique_common></source>
  <vertices id="qv"><input semantic="POSITION" source="#qp"/></vertices>
  <polylist count="2"><input semantic="VERTEX" source="#qv" offset="0"/><input semantic="NORMAL" source="#qn" offset="1"/>
   <vcount>4 3</vcount><p>0 0 1 0 2 0 3 0 3 0 2 0 4 0</p></polylist>
  <polygons count="1"><input semantic="VERTEX" source="#qv" offset="0"/><p>0 1 4</p></polygons>
  <lines count="1"><input semantic="VERTEX" source="#qv" offset="0"/><p>0 1</p></lines>
 </mesh></geometry>
</library_geometries>
<library_nodes><node id="lib"><translate>0 0 5</translate><instance_geometry url="#quad"/></node></library_nodes>
<library_visual_scenes><visual_scene id="s">
 <node><rotate>0 0 1 90</rotate><scale>2 1 1</scale><instance_geometry url="#quad"/>
  <node><translate>10 0 0</translate><instance_node url="#lib"/></node></node>
</visual_scene></library_visual_scenes>
<scene><instance_visual_scene url="#s"/></scene>
</COLLADA>
"""


def test_polylist_polygons_instances_and_transforms(tmp_path):
    f = tmp_path / "shapes.dae"
    f.write_text(_DOC)
    v, t = read_collada(str(f))
    assert len(t) == 2 * (2 + 1 + 1)  # (quad fan + triangle + polygon) twice; the line is no triangle
    _same_as_trimesh(str(f))
    # by hand: rotate 90 about z after scaling x by 2: (x, y, z) -> (-y, 2x, z); the instance
    # also moved by (10, 0, 5) before that
    tri = v[t]
    assert np.allclose(tri[0], [[0, 0, 0], [0, 4, 0], [-1, 4, 0]], atol=1e-6)
    assert np.allclose(tri[4], [[0, 20, 5], [0, 24, 5], [-1, 24, 5]], atol=1e-6)


_EDGES = """ <geometry id="edge{i}"><mesh>
  <source id="e{i}p"><float_array id="e{i}a" count="6">0 0 0 {i} 1 0</float_array>
   <technique_common><accessor source="#e{i}a" count="2" stride="3"/></technique_common></source>
  <vertices id="e{i}v"><input semantic="POSITION" source="#e{i}p"/></vertices>
  <lines count="1"><input semantic="VERTEX" source="#e{i}v" offset="0"/><p>0 1</p></lines>
 </mesh></geometry>
"""


def test_edge_only_geometries_are_left_out_before_parsing(tmp_path):
    """SketchUp's edges (geometries of <lines> only, and their instances) are cut from the text
    before the XML parse (2.6 of alpha-1.5's 3.2 MB): the same triangles as parsing them, and a
    geometry with faces, lines beside them, a comment or CDATA keeps everything (issue #19)."""
    edges = "".join(_EDGES.format(i=i) for i in (1, 2))
    doc = (_DOC.replace("</library_geometries>", edges + "</library_geometries>")
           .replace('<instance_geometry url="#quad"/>\n', '<instance_geometry url="#edge1">'
                    '<bind_material><technique_common/></bind_material></instance_geometry>'
                    '<instance_geometry url="#quad"/><instance_geometry url="#edge2"/>\n'))
    f = tmp_path / "edges.dae"
    f.write_text(doc)
    kept, dropped = collada._drop_edge_geometries(doc.encode())
    assert dropped == {"edge1", "edge2"}  # "quad" has lines too, beside its faces: kept
    assert b"edge" not in kept and b'id="quad"' in kept
    v, t = read_collada(str(f))
    assert len(t) == 2 * 4
    _same_as_trimesh(str(f))
    plain = tmp_path / "shapes.dae"
    plain.write_text(_DOC)
    np.testing.assert_array_equal(read_collada(str(plain))[1], t)
    for hidden in ("<!-- </geometry> -->", "<![CDATA[ x ]]>"):
        whole = doc.replace("<library_nodes>", hidden + "<library_nodes>").encode()
        assert collada._drop_edge_geometries(whole) == (whole, set())


def _without_lxml(monkeypatch):
    import builtins
    real = builtins.__import__

    def no_lxml(name, *a, **kw):
        if name == "lxml" or name.startswith("lxml."):
            raise ImportError("hidden by the test")
        return real(name, *a, **kw)
    monkeypatch.setattr(builtins, "__import__", no_lxml)


def test_lxml_and_elementtree_read_the_same_triangles(tmp_path, shared_dir, monkeypatch):
    """lxml parses when installed (4x faster on alpha-1.5); ElementTree, the fallback, reads the
    very same arrays, namespaces, comments and processing instructions included."""
    pytest.importorskip("lxml")
    d = os.path.join(shared_dir, "scenes", "ompl_app")
    odd = tmp_path / "odd.dae"  # comments and a PI between elements, the default namespace again below
    odd.write_text(_DOC.replace("<library_geometries>", "<!-- c --><?pi x?><library_geometries>")
                   .replace("<node><rotate>", "<node xmlns=\"http://www.collada.org/2005/11/COLLADASchema\"><!-- r -->"
                            "<rotate>"))
    files = [os.path.join(d, f) for f in ("alpha_robot.dae", "Easy_env.dae", "spirelli_robot.dae")] + [str(odd)]
    with_lxml = [read_collada(f) for f in files]
    _without_lxml(monkeypatch)
    for f, (v, t) in zip(files, with_lxml):
        v2, t2 = read_collada(f)
        np.testing.assert_array_equal(v, v2)
        np.testing.assert_array_equal(t, t2)
    assert len(with_lxml[-1][1]) == 8
    with pytest.raises(ValueError, match="not valid XML"):
        bad = tmp_path / "bad.dae"
        bad.write_text(_DOC[:300])
        read_collada(str(bad))


def test_a_document_without_collada_namespace_or_with_a_prefix_reads_the_same(tmp_path):
    plain = tmp_path / "plain.dae"
    plain.write_text(_DOC.replace(' xmlns="http://www.collada.org/2005/11/COLLADASchema"', ""))
    prefixed = tmp_path / "prefixed.dae"  # every element in a prefixed namespace
    import re
    body = re.sub(r"<(/?)([a-z_]+)", r"<\1c:\2", _DOC.split("\n", 1)[1]).replace(
        'xmlns="http', 'xmlns:c="http', 1)
    prefixed.write_text(body)
    v, t = read_collada(str(plain))
    assert len(t) == 8
    for f in (prefixed,):
        v2, t2 = read_collada(str(f))
        np.testing.assert_array_equal(v, v2)
        np.testing.assert_array_equal(t, t2)


def test_what_the_reader_does_not_handle_goes_to_trimesh(tmp_path):
    f = tmp_path / "strips.dae"
    f.write_text(_DOC.replace("<polygons count=\"1\">", "<tristrips count=\"1\">").replace("</polygons>", "</tristrips>"))
    with pytest.raises(Unsupported):
        read_collada(str(f))
    v, t = read_mesh_file(str(f))  # pycollada/trimesh's reading, whatever it makes of it
    tv, tt = collada._trimesh_read(str(f))
    np.testing.assert_array_equal(_triangles(v, t), _triangles(tv, tt))


@pytest.mark.parametrize("text, match", [
    ("\x00\xff garbage", "cannot read mesh"),
    ("<mesh/>", "not COLLADA"),
    (_DOC.replace("0 0 1 0 2 0 3 0", "0 0 1 0 2 0 9 0"), "out of range"),
    (_DOC.replace("2 1 0 0 1 0", "2 1 0 0 x 0"), "malformed"),
    (_DOC.replace("<vcount>4 3</vcount>", "<vcount>4 4</vcount>"), "cannot read mesh"),
])
def test_bad_collada_is_a_clear_scene_error(tmp_path, text, match, monkeypatch):
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "cache"))
    f = tmp_path / "bad.dae"
    f.write_text(text)
    with pytest.raises(SceneError, match=match):
        read_mesh(str(f))
    assert not os.path.isdir(tmp_path / "cache" / "meshes") or not os.listdir(tmp_path / "cache" / "meshes")


def test_converted_meshes_are_cached_by_content(tmp_path, monkeypatch, shared_dir):
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "cache"))
    src = os.path.join(shared_dir, "scenes", "ompl_app", "Easy_env.dae")
    f = tmp_path / "env.dae"
    f.write_bytes(open(src, "rb").read())
    v, t = read_mesh(str(f))
    assert len(os.listdir(tmp_path / "cache" / "meshes")) == 1
    monkeypatch.setattr(collada, "read_collada", lambda p: pytest.fail("read again despite the cache"))
    v2, t2 = read_mesh(str(f))
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(t, t2)
    monkeypatch.undo()
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "cache"))
    vc, _ = read_mesh(str(f), centre="unique")  # another conversion, another entry
    assert not np.allclose(vc, v) and len(os.listdir(tmp_path / "cache" / "meshes")) == 2
    f.write_text(open(src).read().replace("<matrix>1.0000000", "<matrix>2.0000000", 1))  # other content
    v3, _ = read_mesh(str(f))
    assert not np.allclose(v3, v) and len(os.listdir(tmp_path / "cache" / "meshes")) == 3


def test_unique_rows_is_numpy_unique_in_first_occurrence_order():
    rng = np.random.default_rng(3)
    for n in (0, 1, 7, 2000):
        a = rng.integers(-3, 3, (n, 3))
        first, inv = unique_rows(a)
        u = np.unique(a, axis=0) if n else np.zeros((0, 3))
        assert len(first) == len(u) and list(first) == sorted(first)
        np.testing.assert_array_equal(a[first][inv], a)
