"""The content-keyed cache (pathmod.cache) behind converted meshes and built OMPL.app scenes: a
hit answers as a fresh build does, a corrupt entry is rebuilt and never trusted, other content
gets another key, writes are atomic."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from pathmod import cache
from pathmod.scenes import collada, ompl_app
from pathmod.scenes.ompl_app import load_ompl_app, noisy_path


@pytest.fixture
def easy(tmp_path, shared_dir, monkeypatch):
    """Easy's files in a folder of their own, with an empty cache."""
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "cache"))
    src = os.path.join(shared_dir, "scenes", "ompl_app")
    d = tmp_path / "easy"
    d.mkdir()
    for f in ("Easy.cfg", "Easy_env.dae", "Easy_robot.dae", "Easy.path"):
        shutil.copy(os.path.join(src, f), d / f)
    return d


def _entries(tmp_path, sub):
    d = tmp_path / "cache" / sub
    return sorted(os.listdir(d)) if d.is_dir() else []


def _answers(scene, states):
    c = scene.checker("fcl")
    return c.valid_batch(states), c.edges_valid(states)


def _states(scene):
    q = noisy_path(scene, 0).states
    rng = np.random.default_rng(5)
    rand = scene.space.sample_uniform(rng, 200)
    return np.concatenate([q, rand])


def test_a_cache_hit_answers_as_the_first_build(easy, tmp_path, monkeypatch):
    cold = load_ompl_app(str(easy / "Easy.cfg"))
    assert len(_entries(tmp_path, "scenes")) == 1 and len(_entries(tmp_path, "meshes")) == 2
    q = _states(cold)
    # a hit reads neither mesh nor text and compiles nothing
    monkeypatch.setattr(ompl_app, "read_mesh", lambda *a, **k: pytest.fail("meshes read despite the cache"))
    monkeypatch.setattr(ompl_app, "build_mjcf", lambda *a, **k: pytest.fail("MJCF written despite the cache"))
    warm = load_ompl_app(str(easy / "Easy.cfg"))
    assert warm.spec_template is None and warm.xml == cold.xml
    for name in ("mesh_vert", "mesh_face", "geom_size", "geom_pos", "geom_quat", "geom_rbound", "geom_aabb"):
        np.testing.assert_array_equal(getattr(warm.model, name), getattr(cold.model, name), err_msg=name)
    assert np.array_equal(warm.start, cold.start) and warm.space.low == cold.space.low
    for a, b in zip(_answers(cold, q), _answers(warm, q)):
        np.testing.assert_array_equal(a, b)
    assert (~_answers(cold, q)[0]).any() and _answers(cold, q)[0].any()  # both answers occur
    assert warm.resolution == cold.resolution
    assert warm.spec().compile().nmeshvert == cold.model.nmeshvert  # its spec, parsed on demand


@pytest.mark.parametrize("damage", ["flip", "truncate", "garbage", "empty", "wrong arrays"])
def test_a_corrupt_entry_is_rebuilt_never_trusted(easy, tmp_path, damage):
    cold = load_ompl_app(str(easy / "Easy.cfg"))
    q = _states(cold)
    want = _answers(cold, q)
    for sub in ("scenes", "meshes"):
        for name in _entries(tmp_path, sub):
            p = tmp_path / "cache" / sub / name
            data = bytearray(p.read_bytes())
            if damage == "flip":  # inside the arrays' bytes: only the CRC-32 tells
                for i in range(len(data) // 3, 2 * len(data) // 3, 97):
                    data[i] ^= 0x55
            elif damage == "truncate":
                data = data[: len(data) // 2]
            elif damage == "garbage":
                data = bytearray(b"not a zip file at all" * 10)
            elif damage == "empty":
                data = bytearray()
            else:  # a whole, readable file with the wrong content
                import io
                buf = io.BytesIO()
                np.savez(buf, v=np.zeros((3, 3)), f=np.array([[0, 1, 7]]), xml=np.zeros(3, np.uint8),
                         mjb=np.zeros(8, np.uint8))
                data = bytearray(buf.getvalue())
            p.write_bytes(bytes(data))
    warm = load_ompl_app(str(easy / "Easy.cfg"))
    for a, b in zip(want, _answers(warm, q)):
        np.testing.assert_array_equal(a, b)
    # rebuilt and written again: the next load is a hit
    assert cache.load_arrays("scenes", _entries(tmp_path, "scenes")[0][:-4], ("xml", "mjb")) is not None
    for name in _entries(tmp_path, "meshes"):
        assert collada._mesh_ok(cache.load_arrays("meshes", name[:-4], ("v", "f")))
    assert not [n for sub in ("scenes", "meshes") for n in _entries(tmp_path, sub) if n.endswith(".tmp")]


def test_a_corrupt_mesh_entry_is_converted_again(easy, tmp_path, monkeypatch):
    env = str(easy / "Easy_env.dae")
    v, f = ompl_app.read_mesh(env)
    (name,) = _entries(tmp_path, "meshes")
    p = tmp_path / "cache" / "meshes" / name
    p.write_bytes(p.read_bytes()[:100])
    calls = []
    real = collada.read_collada
    monkeypatch.setattr(collada, "read_collada", lambda path: calls.append(path) or real(path))
    v2, f2 = ompl_app.read_mesh(env)
    assert calls == [env]
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(f, f2)


def test_other_content_gets_another_key(easy, tmp_path):
    cfg = easy / "Easy.cfg"
    load_ompl_app(str(cfg))
    scenes, meshes = _entries(tmp_path, "scenes"), _entries(tmp_path, "meshes")
    text = cfg.read_text()
    assert "start.x = 270.0" in text
    cfg.write_text(text.replace("start.x = 270.0", "start.x = 271.0"))
    moved = load_ompl_app(str(cfg))
    assert moved.start[0] == 271.0
    assert len(_entries(tmp_path, "scenes")) == 2 and _entries(tmp_path, "meshes") == meshes  # meshes reused
    env = easy / "Easy_env.dae"
    env.write_text(env.read_text().replace("<matrix>1", "<matrix>2", 1))
    other = load_ompl_app(str(cfg))
    assert len(_entries(tmp_path, "scenes")) == 3 and len(_entries(tmp_path, "meshes")) == 3
    assert not np.array_equal(other.model.mesh_vert, moved.model.mesh_vert)
    assert scenes[0] in _entries(tmp_path, "scenes")  # older entries stay, never read for this content


def test_a_copy_under_another_name_is_its_own_scene(easy, tmp_path):
    """A .cfg without name= takes its file's name, which its content does not hold."""
    import re
    text = re.sub(r"(?m)^name\s*=.*\n", "", (easy / "Easy.cfg").read_text())
    for n in ("One", "Other"):
        (easy / f"{n}.cfg").write_text(text)
    a = load_ompl_app(str(easy / "One.cfg"))
    b = load_ompl_app(str(easy / "Other.cfg"))
    assert (a.name, b.name) == ("One", "Other") and 'model="Other"' in b.xml and b.model.names.startswith(b"Other")


def test_the_key_holds_the_code_that_computes_the_entry(easy, tmp_path, monkeypatch):
    load_ompl_app(str(easy / "Easy.cfg"))
    monkeypatch.setitem(cache._code, ("pathmod.scenes.ompl_app", "pathmod.scenes.collada"), b"edited")
    load_ompl_app(str(easy / "Easy.cfg"))
    assert len(_entries(tmp_path, "scenes")) == 2


def test_store_is_atomic_and_a_read_only_cache_costs_only_time(tmp_path, monkeypatch):
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "c"))
    cache.store_arrays("x", "k", a=np.arange(5))
    assert os.listdir(tmp_path / "c" / "x") == ["k.npz"]
    np.testing.assert_array_equal(cache.load_arrays("x", "k", ("a",))["a"], np.arange(5))
    assert cache.load_arrays("x", "k", ("a", "b")) is None  # an array missing: a miss
    assert cache.load_arrays("x", "k", ("a",), check=lambda a: a["a"].sum() == 0) is None
    monkeypatch.setenv("PATHMOD_CACHE", "/proc/no/such/dir")
    cache.store_arrays("x", "k", a=np.arange(5))  # nothing written, nothing raised
    assert cache.load_arrays("x", "k", ("a",)) is None


def test_a_corrupt_convex_decomposition_entry_is_a_miss(tmp_path):
    """pathmod.convex's cached parts: a damaged file is decomposed again, not a crash."""
    from pathmod import convex
    good = convex.Decomposition(((np.eye(3), np.array([[0, 1, 2]])),), 0.0, 0.0, 1.0, 0.1)
    p = str(tmp_path / "parts.npz")
    convex._store(p, good)
    assert convex._load(p).parts[0][1].tolist() == [[0, 1, 2]]
    data = open(p, "rb").read()
    for bad in (data[: len(data) // 2], data[:40] + bytes(len(data) - 40), b"garbage"):
        with open(p, "wb") as f:
            f.write(bad)
        assert convex._load(p) is None
