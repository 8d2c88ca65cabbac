import msgpack
import numpy as np
import pytest

from pathmod.codec import CodecError, decode_array, encode_array
from pathmod.path import Path, PathError, load_path
from pathmod.space import JointSpace, SE3Space

SP = SE3Space((-1, -1, -1), (1, 1, 1), 0.5)


def line(n):
    q = np.zeros((n, 7)); q[:, 0] = np.linspace(-0.5, 0.5, n); q[:, 3] = 1
    return q


def test_length_and_nodes():
    p = Path(line(11), SP)
    assert p.nodes == 11 and len(p) == 11
    assert p.length() == pytest.approx(1.0)
    assert Path(np.zeros((0, 7)), SP).length() == 0
    assert Path(line(1), SP).length() == 0


@pytest.mark.parametrize("ext", [".npy", ".msgpack"])
def test_save_load_round_trip(tmp_path, ext):
    p = Path(line(5), SP, {"scene": "x", "operator": "ada"})
    f = str(tmp_path / f"p{ext}")
    p.save(f)
    q = load_path(f, SP)
    assert np.array_equal(q.states, p.states)
    if ext == ".msgpack":
        assert q.metadata == {"scene": "x", "operator": "ada"}
        assert Path.from_msgpack(open(f, "rb").read()).space == SP


def test_msgpack_schema_is_raw_little_endian(tmp_path):
    blob = Path(line(3), SP).to_msgpack()
    m = msgpack.unpackb(blob)
    assert m["format"] == "pathmod.path" and m["version"] == 1
    assert m["array"]["dtype"] == "<f8" and m["array"]["shape"] == [3, 7]
    assert isinstance(m["array"]["data"], bytes) and len(m["array"]["data"]) == 3 * 7 * 8
    assert m["space"]["type"] == "se3"


def test_bad_paths_are_rejected(tmp_path):
    with pytest.raises(PathError, match="dimension"):
        Path(np.zeros((3, 6)), SP)
    bad = line(3); bad[1, 2] = np.nan
    with pytest.raises(PathError, match="NaN"):
        Path(bad, SP)
    with pytest.raises(PathError, match="no such file"):
        load_path(str(tmp_path / "missing.npy"), SP)
    f = tmp_path / "junk.msgpack"; f.write_bytes(b"\xc1\xff garbage")
    with pytest.raises(PathError):
        load_path(str(f), SP)
    f = tmp_path / "junk.npy"; f.write_bytes(b"not numpy")
    with pytest.raises(PathError):
        load_path(str(f), SP)
    with pytest.raises(PathError, match="file type"):
        Path(line(2), SP).save(str(tmp_path / "x.txt"))
    f = tmp_path / "v2.msgpack"
    f.write_bytes(msgpack.packb({"format": "pathmod.path", "version": 99}))
    with pytest.raises(PathError, match="version"):
        load_path(str(f), SP)


def test_load_checks_dimension_against_space(tmp_path):
    f = str(tmp_path / "j.npy")
    np.save(f, np.zeros((4, 2)))
    assert load_path(f, JointSpace((-1, -1), (1, 1))).nodes == 4
    with pytest.raises(PathError, match="dimension"):
        load_path(f, SP)


def test_codec_validation():
    a = np.arange(6, dtype=np.float64).reshape(2, 3)
    assert np.array_equal(decode_array(encode_array(a)), a)
    m = encode_array(a)
    with pytest.raises(CodecError, match="bytes"):
        decode_array({**m, "data": m["data"][:-1]})
    with pytest.raises(CodecError, match="dtype"):
        decode_array({**m, "dtype": "object"})
    with pytest.raises(CodecError, match="limit"):
        decode_array(m, max_bytes=10)
    with pytest.raises(CodecError, match="2-D"):
        decode_array(encode_array(np.zeros(3)), ndim=2)
    with pytest.raises(CodecError):
        decode_array({**m, "shape": [-1, 3]})
    with pytest.raises(CodecError):
        decode_array("nope")
