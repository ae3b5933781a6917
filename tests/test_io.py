"""hsurf.read / hsurf.write: every format round-trips, bad files fail cleanly, writes are atomic."""

from __future__ import annotations

import os
import re
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import hsurf
from hsurf import cli, io
from hsurf.errors import InputError, PointCloudFileError

from conftest import shared_data

#: UTM-like coordinates: float64 precision matters (1e-9 m at 5e6 m is beyond float32).
UTM = np.array([500000.0, 4500000.0, 120.0])


def cloud(n: int = 200, seed: int = 0, offset=None) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 points and (n, 3) float32 unit normals."""
    gen = np.random.default_rng(seed)
    points = gen.normal(size=(n, 3)) * 10.0
    if offset is not None:
        points = points + offset
    normals = gen.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals.astype(np.float32)


def leftovers(folder, name: str) -> list:
    """Temporary files atomic_output may have left beside `name`."""
    return [p for p in folder.iterdir() if p.name.startswith(f".{name}.")]


# --- generated files, every format -------------------------------------------------------

@pytest.mark.parametrize("suffix", [".xyz", ".txt", ".csv", ".pts", ".ply", ".pcd", ".npy",
                                    ".las", ".laz"])
def test_points_and_normals_round_trip(tmp_path, suffix):
    points, normals = cloud(300, offset=UTM)
    path = tmp_path / f"cloud{suffix}"
    hsurf.write(path, points, normals)
    back, attributes = hsurf.read(path)
    assert back.dtype == np.float64 and back.shape == points.shape
    if suffix in (".las", ".laz"):
        scales = attributes[io.LAS_SOURCE].header.scales
        assert np.all(np.abs(back - points) <= scales / 2 + 1e-9)
        assert np.all(scales <= 1e-6)  # UTM extent of a few metres: sub-micrometre scales
    else:
        np.testing.assert_array_equal(back, points)  # full float64 precision
    assert attributes["normals"].dtype == np.float32
    np.testing.assert_array_equal(attributes["normals"], normals)
    assert leftovers(tmp_path, path.name) == []


@pytest.mark.parametrize("suffix", [".xyz", ".csv", ".pts", ".ply", ".pcd", ".npy", ".las"])
def test_points_without_normals_and_empty_clouds(tmp_path, suffix):
    points, _ = cloud(50)
    hsurf.write(tmp_path / f"a{suffix}", points)
    back, attributes = hsurf.read(tmp_path / f"a{suffix}")
    assert "normals" not in attributes
    np.testing.assert_allclose(back, points, atol=1e-6)
    # An empty cloud reads back as empty (text tables get a header line, not 0 bytes).
    hsurf.write(tmp_path / f"e{suffix}", np.zeros((0, 3)))
    empty, _ = hsurf.read(tmp_path / f"e{suffix}")
    assert empty.shape == (0, 3)
    hsurf.write(tmp_path / f"n{suffix}", np.zeros((0, 3)), np.zeros((0, 3), np.float32))
    empty, attributes = hsurf.read(tmp_path / f"n{suffix}")
    assert empty.shape == (0, 3)
    if suffix != ".pts":  # a .pts file holds a point count, no column names
        assert attributes["normals"].shape == (0, 3)


def test_float32_points_stay_float32_exact_in_ply_and_pcd(tmp_path):
    points = cloud(100)[0].astype(np.float32)
    for name in ("f.ply", "f.pcd"):
        hsurf.write(tmp_path / name, points)
        back, _ = hsurf.read(tmp_path / name)
        np.testing.assert_array_equal(back, points.astype(np.float64))
    assert b"property float x" in (tmp_path / "f.ply").read_bytes()[:300]
    assert b"SIZE 4 4 4" in (tmp_path / "f.pcd").read_bytes()[:300]


def test_nan_normals_round_trip(tmp_path):
    points, normals = cloud(20)
    normals[3] = np.nan
    for name in ("n.xyz", "n.ply", "n.pcd", "n.npy", "n.las"):
        hsurf.write(tmp_path / name, points, normals)
        _, attributes = hsurf.read(tmp_path / name)
        np.testing.assert_array_equal(attributes["normals"], normals)


# --- text ----------------------------------------------------------------------------------

def test_text_variants(tmp_path):
    (tmp_path / "c.csv").write_text("# a comment\n1,2,3,7\n4,5,6,8\n")
    points, attributes = hsurf.read(tmp_path / "c.csv")
    np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(attributes["column_3"], [7, 8])
    (tmp_path / "s.pts").write_text("2\n1 2 3 10\n4 5 6 20\n")
    points, attributes = hsurf.read(tmp_path / "s.pts")
    assert points.shape == (2, 3) and list(attributes) == ["column_3"]
    (tmp_path / "h.txt").write_text("x y z nx ny nz intensity\n1 2 3 0 0 1 5\n4 5 6 1 0 0 6\n")
    points, attributes = hsurf.read(tmp_path / "h.txt")
    np.testing.assert_array_equal(attributes["normals"], [[0, 0, 1], [1, 0, 0]])
    np.testing.assert_array_equal(attributes["intensity"], [5, 6])
    (tmp_path / "rgb.xyz").write_text("1 2 3 255 0 0\n4 5 6 0 128 0\n")
    _, attributes = hsurf.read(tmp_path / "rgb.xyz")
    assert "normals" not in attributes and len(attributes) == 3  # colours are not normals


def test_semicolons_quoted_names_and_a_byte_order_mark(tmp_path):
    """Spreadsheet exports: ';' tables, quoted column names, a BOM, a header written with
    another separator than the rows."""
    expected = [[1, 2, 3], [4, 5, 6.5]]
    (tmp_path / "semi.csv").write_text("x;y;z;intensity\n1;2;3;9\n4;5;6.5;8\n")
    points, attributes = hsurf.read(tmp_path / "semi.csv")
    np.testing.assert_array_equal(points, expected)
    np.testing.assert_array_equal(attributes["intensity"], [9, 8])
    (tmp_path / "quoted.csv").write_text('"X","Y","Z"\n1,2,3\n4,5,6.5\n')
    np.testing.assert_array_equal(hsurf.read(tmp_path / "quoted.csv")[0], expected)
    (tmp_path / "bom.xyz").write_bytes(b"\xef\xbb\xbf1 2 3\n4 5 6.5\n")
    np.testing.assert_array_equal(hsurf.read(tmp_path / "bom.xyz")[0], expected)
    (tmp_path / "mixed.csv").write_text("x y z\n# rows follow\n1,2,3\n4,5,6.5\n")
    np.testing.assert_array_equal(hsurf.read(tmp_path / "mixed.csv")[0], expected)
    (tmp_path / "decimal.csv").write_text("x;y;z\n1,5;2;3\n")
    with pytest.raises(PointCloudFileError, match="decimal commas are not read"):
        hsurf.read(tmp_path / "decimal.csv")


def test_named_columns_in_any_order_and_float32_points_read_back(tmp_path):
    """A header may name x, y, z anywhere (time-first SBET exports, id columns): they become
    the point, the rest attributes in file order; one x, y and z each is required. float32
    points written as text read back to the same values."""
    (tmp_path / "t.csv").write_text("time,X,y,z,nx,ny,nz\n7.5,1,2,3,0,0,1\n8.5,4,5,6,1,0,0\n")
    points, attributes = hsurf.read(tmp_path / "t.csv")
    np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(attributes["time"], [7.5, 8.5])
    np.testing.assert_array_equal(attributes["normals"], [[0, 0, 1], [1, 0, 0]])
    assert set(attributes) == {"normals", "time"}
    for header in ("a b c", "x x y z"):
        (tmp_path / "bad.txt").write_text(f"{header}\n" + "1 2 3 4\n"[: 2 * len(header.split())])
        with pytest.raises(PointCloudFileError, match="must name one x, one y and one z"):
            hsurf.read(tmp_path / "bad.txt")
    single = np.array([[654321.1, 4321987.5, 123.456], [1e-3, -2.5, 7.0]], dtype=np.float32)
    for suffix in (".xyz", ".csv", ".pts"):
        hsurf.write(tmp_path / f"f32{suffix}", single)
        back, _ = hsurf.read(tmp_path / f"f32{suffix}")
        np.testing.assert_array_equal(back, single.astype(np.float64), err_msg=suffix)


def test_file_fields_named_like_hsurf_metadata_stay_data(tmp_path):
    """A field whose name starts with an underscore (hsurf's metadata namespace) is read as
    field_<name>: a CSV column "_las" no longer crashes the LAS writer, a PLY property
    "_hidden" is no longer dropped, "_pcd_size" no longer breaks PCD. A LAS dimension "_q"
    goes back into "_q" (not a second dimension); a header naming a column twice keeps both."""
    laspy = pytest.importorskip("laspy")
    rows = "\n".join(f"{i},{i % 7},{i % 5},{i % 3}" for i in range(50))
    for name, out in (("_las", "o.las"), ("_pcd_size", "o.pcd"), ("_viewpoint", "o.ply"),
                      ("_hidden", "o.npy")):
        (tmp_path / "t.csv").write_text(f"x,y,z,{name}\n{rows}\n")
        points, attributes = hsurf.read(tmp_path / "t.csv")
        np.testing.assert_array_equal(attributes["field" + name], np.arange(50) % 3)
        hsurf.write(tmp_path / out, points, attributes=attributes)
        if out != "o.npy":  # (N, 3) arrays hold no attributes
            _, back = hsurf.read(tmp_path / out)
            np.testing.assert_array_equal(back["field" + name], np.arange(50) % 3, err_msg=out)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams("_q", "u2")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(50.0), np.arange(50.0) % 7, np.zeros(50)
    las["_q"] = np.arange(50, dtype=np.uint16)
    las.write(tmp_path / "q.las")
    points, attributes = hsurf.read(tmp_path / "q.las")
    attributes["field_q"] = attributes["field_q"] + 1  # an edit goes back into "_q"
    hsurf.write(tmp_path / "q2.las", points, attributes=attributes)
    back = laspy.read(tmp_path / "q2.las")
    assert list(back.point_format.extra_dimension_names) == ["_q"]
    np.testing.assert_array_equal(back["_q"], np.arange(1, 51))
    (tmp_path / "twice.csv").write_text("x,y,z,a,a_2,a\n1,2,3,4,5,6\n")
    _, attributes = hsurf.read(tmp_path / "twice.csv")  # no suffix lands on a real column
    assert {k: float(v[0]) for k, v in attributes.items()} == {"a": 4, "a_2": 5, "a_3": 6}
    (tmp_path / "xyzX.csv").write_text("x,y,z,intensity,X\n1,2,3,4,5\n")
    points, attributes = hsurf.read(tmp_path / "xyzX.csv")  # the first three are x y z
    assert points.tolist() == [[1, 2, 3]] and float(attributes["X"][0]) == 5
    # "_h" beside a real "field_h": both kept, and an edit goes back where it was read from.
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams("_h", "f4"),
                           laspy.ExtraBytesParams("field_h", "f4")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(3.0), np.zeros(3), np.zeros(3)
    las["_h"], las["field_h"] = np.ones(3), np.full(3, 2.0)
    las.write(tmp_path / "h.las")
    points, attributes = hsurf.read(tmp_path / "h.las")
    assert float(attributes["field_h"][0]) == 2 and float(attributes["field_h_2"][0]) == 1
    attributes["field_h"] = attributes["field_h"] + 10
    hsurf.write(tmp_path / "h2.las", points, attributes=attributes)
    back = laspy.read(tmp_path / "h2.las")
    assert float(back["_h"][0]) == 1 and float(back["field_h"][0]) == 12
    # A new attribute whose 32-character name would be an existing dimension's gets its own.
    long = "abcdefghijklmnopqrstuvwxyz012345"
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams(long, "f4")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(3.0), np.zeros(3), np.zeros(3)
    las[long] = np.ones(3)
    las.write(tmp_path / "long.las")
    points, attributes = hsurf.read(tmp_path / "long.las")
    attributes[long + "6789"] = np.full(3, 2.0)
    hsurf.write(tmp_path / "long2.las", points, attributes=attributes)
    back = laspy.read(tmp_path / "long2.las")
    assert float(back[long][0]) == 1
    assert float(back["abcdefghijklmnopqrstuvwxyz0123_2"][0]) == 2


def test_attribute_names_any_format_can_hold(tmp_path):
    """Names a format cannot hold as they are are written under names it can, none dropped:
    non-ASCII and spaces become "_" (PLY, PCD), LAS's 32 characters stay unique, and two
    names that become the same get a suffix."""
    pytest.importorskip("laspy")
    points = np.random.default_rng(0).normal(size=(40, 3))
    long = "quality_of_return_measurement_pass_"
    attributes = {"température": np.arange(40.0), "a b": np.ones(40), "a_b": np.zeros(40),
                  long + "one": np.full(40, 1.0), long + "two": np.full(40, 2.0)}
    cut = ["quality_of_return_measurement_pa", "quality_of_return_measurement__2"]
    for suffix in (".ply", ".pcd", ".las"):
        hsurf.write(tmp_path / f"n{suffix}", points, attributes=attributes)
        _, back = hsurf.read(tmp_path / f"n{suffix}")
        names = ["temp_rature", "a_b", "a_b_2"] + (
            cut if suffix == ".las" else [long + "one", long + "two"])
        values = [float(back[name][1]) for name in names]
        assert values == [1.0, 1.0, 0.0, 1.0, 2.0], (suffix, sorted(back))


def test_text_file_without_rows_reads_as_empty_without_a_warning(tmp_path):
    (tmp_path / "h.xyz").write_text("# no points yet\nx y z nx ny nz\n")
    (tmp_path / "abc.xyz").write_text("a b c\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NumPy's "input contained no data" must not leak out
        points, attributes = hsurf.read(tmp_path / "h.xyz")
        with pytest.raises(PointCloudFileError, match="must name one x, one y and one z"):
            hsurf.read(tmp_path / "abc.xyz")
    assert points.shape == (0, 3) and attributes["normals"].shape == (0, 3)


@pytest.mark.parametrize("content, message", [
    ("3\n1 2 3\n4 5 6\n", "declares 3 points"),
    ("1 2 3\n4 5\n", "not a table of numbers"),
    ("1 2\n3 4\n", "at least 3 columns"),
    ("a b c d\n1 2 3 4\n", "must name one x, one y and one z"),
])
def test_bad_text_files(tmp_path, content, message):
    (tmp_path / "bad.xyz").write_text(content)
    with pytest.raises(PointCloudFileError, match=message):
        hsurf.read(tmp_path / "bad.xyz")


# --- PLY -----------------------------------------------------------------------------------

def test_ply_ascii_binary_big_endian_and_attributes(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    points, normals = cloud(120)
    gen = np.random.default_rng(5)
    attributes = {
        "red": gen.integers(0, 256, 120).astype(np.uint8),
        "label": gen.integers(-5, 5, 120).astype(np.int64),  # stored as int32
        "flag": gen.integers(0, 2, 120).astype(bool),          # stored as uchar
        "weights": gen.normal(size=(120, 2)).astype(np.float32),
    }
    for ascii in (False, True):
        path = tmp_path / f"a{int(ascii)}.ply"
        hsurf.write(path, points, normals, attributes, ascii=ascii)
        assert (b"format ascii" in path.read_bytes()[:40]) == ascii
        back, got = hsurf.read(path)
        np.testing.assert_array_equal(back, points)
        np.testing.assert_array_equal(got["normals"], normals)
        np.testing.assert_array_equal(got["red"], attributes["red"])
        assert got["label"].dtype == np.int32
        np.testing.assert_array_equal(got["label"], attributes["label"])
        np.testing.assert_array_equal(got["flag"], attributes["flag"].astype(np.uint8))
        np.testing.assert_array_equal(got["weights_1"], attributes["weights"][:, 1])
    # Big-endian with faces (a mesh): the vertices are read, the faces ignored.
    vertex = np.zeros(4, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("quality", ">f8")])
    vertex["x"] = [0, 1, 0, 0]
    vertex["quality"] = [1, 2, 3, 4]
    faces = np.array([([0, 1, 2],), ([0, 2, 3],)], dtype=[("vertex_indices", "O")])
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                     plyfile.PlyElement.describe(faces, "face")],
                    byte_order=">").write(str(tmp_path / "mesh.ply"))
    back, got = hsurf.read(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(back[:, 0], [0, 1, 0, 0])
    np.testing.assert_array_equal(got["quality"], [1, 2, 3, 4])
    assert got["quality"].dtype.isnative


@pytest.mark.parametrize("suffix", [".xyz", ".pts", ".csv", ".ply", ".las", ".laz", ".pcd",
                                    ".npy", ".bin"])
def test_every_read_error_names_its_file(tmp_path, suffix):
    """Damaged copies of a good file (cut at several places, bytes overwritten, garbage):
    whatever is raised is a PointCloudFileError whose message begins with the file's path."""
    points, normals = cloud(200)
    good = tmp_path / f"good{suffix}"
    hsurf.write(good, points, None if suffix == ".bin" else normals)
    raw = good.read_bytes()
    gen = np.random.default_rng(len(suffix))
    damaged = {f"cut{i}": raw[:int(len(raw) * f)] for i, f in enumerate((0.021, 0.303, 0.771))}
    damaged["garbage"] = gen.integers(0, 256, 3000).astype(np.uint8).tobytes()
    for i in range(4):
        flipped = bytearray(raw)
        at = gen.integers(0, min(len(raw), 400), 8)
        flipped[at[0]:at[0] + 8] = gen.integers(0, 256, 8).astype(np.uint8).tobytes()
        damaged[f"flip{i}"] = bytes(flipped)
    errors = 0
    for name, data in damaged.items():
        path = tmp_path / f"{name}{suffix}"
        path.write_bytes(data)
        try:
            hsurf.read(path)
        except PointCloudFileError as exc:
            errors += 1
            assert str(exc).startswith(f"{path}: "), str(exc)
    assert errors >= 3  # at least the garbage and the cut at 2 %, mid-record or mid-header


def test_a_reader_message_without_the_path_gets_it(tmp_path, monkeypatch):
    import dataclasses

    from hsurf.io import formats

    def reader(path):
        raise PointCloudFileError("the header is odd")

    fake = dataclasses.replace(formats.format_for(Path("a.xyz")), reader=reader)
    monkeypatch.setattr(io, "format_for", lambda path, **_: fake)
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    with pytest.raises(PointCloudFileError) as caught:
        hsurf.read(tmp_path / "a.xyz")
    assert str(caught.value) == f"{tmp_path / 'a.xyz'}: the header is odd"


def test_bad_ply_files(tmp_path):
    points, normals = cloud(100)
    hsurf.write(tmp_path / "good.ply", points, normals)
    raw = (tmp_path / "good.ply").read_bytes()
    cases = {
        "truncated.ply": raw[:-7],
        "short.ply": raw[:-24 * 10],  # ten whole records missing
        "lying.ply": raw.replace(b"element vertex 100", b"element vertex 100000"),
        "garbage.ply": bytes(range(256)) * 4,
        "noheader.ply": raw[:raw.index(b"end_header")],
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PointCloudFileError, match=name):
            hsurf.read(tmp_path / name)
    (tmp_path / "nov.ply").write_text("ply\nformat ascii 1.0\nelement face 0\n"
                                      "property list uchar int vertex_indices\nend_header\n")
    with pytest.raises(PointCloudFileError, match="no 'vertex' element"):
        hsurf.read(tmp_path / "nov.ply")


# --- PCD -----------------------------------------------------------------------------------

@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_encodings_round_trip_every_field(tmp_path, encoding):
    points, normals = cloud(150, offset=UTM)
    gen = np.random.default_rng(2)
    rgb = gen.integers(0, 2**24, 150).astype(np.uint32).view(np.float32)  # PCL packed colour
    attributes = {
        "rgb": rgb,
        "intensity": gen.random(150).astype(np.float32),
        "label": gen.integers(0, 9, 150).astype(np.uint16),
        "ring": gen.integers(-100, 100, 150).astype(np.int8),
        "histogram": gen.random((150, 5)).astype(np.float64),  # COUNT 5
        "_pcd_viewpoint": (1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0),
        "_pcd_size": (15, 10),  # an organised cloud keeps its grid
    }
    path = tmp_path / "c.pcd"
    hsurf.write(path, points, normals, attributes, encoding=encoding)
    head = path.read_bytes()[:600]
    assert f"DATA {encoding}\n".encode() in head and b"WIDTH 15\nHEIGHT 10\n" in head
    back, got = hsurf.read(path)
    np.testing.assert_array_equal(back, points)
    np.testing.assert_array_equal(got["normals"], normals)
    for key in ("rgb", "intensity", "label", "ring", "histogram"):
        assert got[key].dtype == attributes[key].dtype, key
        np.testing.assert_array_equal(got[key].view(np.uint8), attributes[key].view(np.uint8))
    assert got["_pcd_viewpoint"] == attributes["_pcd_viewpoint"]
    np.testing.assert_array_equal(got["_viewpoint"], [1, 2, 3])


def test_pcd_padding_and_incompressible_data(tmp_path):
    header = ("VERSION 0.7\nFIELDS x y z _\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
              "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n")
    (tmp_path / "pad.pcd").write_text(header + "1 2 3 0\n4 5 6 0\n")
    points, attributes = hsurf.read(tmp_path / "pad.pcd")
    np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6]])
    assert [k for k in attributes if not k.startswith("_")] == []
    noise = np.random.default_rng(0).random((5000, 3))  # float64: LZF cannot shrink it
    hsurf.write(tmp_path / "noise.pcd", noise, encoding="binary_compressed")
    np.testing.assert_array_equal(hsurf.read(tmp_path / "noise.pcd")[0], noise)


def test_bad_pcd_files(tmp_path):
    points = cloud(40)[0].astype(np.float32)
    for encoding in ("ascii", "binary", "binary_compressed"):
        hsurf.write(tmp_path / f"{encoding}.pcd", points, encoding=encoding)
    binary = (tmp_path / "binary.pcd").read_bytes()
    ascii = (tmp_path / "ascii.pcd").read_bytes()
    compressed = (tmp_path / "binary_compressed.pcd").read_bytes()
    cases = {
        "short_binary.pcd": (binary[:-12 * 5], "declares 40 points"),  # 5 whole records gone
        "cut_binary.pcd": (binary[:-7], "truncated"),
        "lying_binary.pcd": (binary.replace(b"WIDTH 40", b"WIDTH 4000")
                             .replace(b"POINTS 40", b"POINTS 4000"), "declares 4000 points"),
        "lying_ascii.pcd": (ascii.replace(b"WIDTH 40", b"WIDTH 41")
                            .replace(b"POINTS 40", b"POINTS 41"), "declares 41 points"),
        "wide_ascii.pcd": (ascii[:-1] + b" 1.0\n", "data line 40 has 4 values"),
        "cut_compressed.pcd": (compressed[:-9], "truncated binary_compressed"),
        "lying_compressed.pcd": (compressed.replace(b"POINTS 40", b"POINTS 41")
                                 .replace(b"WIDTH 40", b"WIDTH 41"), "compressed block"),
        "corrupt_compressed.pcd": (compressed[:compressed.index(b"DATA")]
                                   + b"DATA binary_compressed\n"
                                   + struct.pack("<II", 20, 480) + b"\xff" * 20,
                                   "corrupt binary_compressed"),
        "size.pcd": (binary.replace(b"WIDTH 40", b"WIDTH 39"), "does not equal POINTS"),
        "fields.pcd": (binary.replace(b"SIZE 4 4 4", b"SIZE 4 4"), "same number of fields"),
        "type.pcd": (binary.replace(b"TYPE F F F", b"TYPE F F Q"), "unsupported TYPE"),
        "nodata.pcd": (binary[:binary.index(b"DATA")], "no DATA line"),
        "encoding.pcd": (binary.replace(b"DATA binary", b"DATA zipped"), "unknown DATA"),
        "noxyz.pcd": (binary.replace(b"FIELDS x y z", b"FIELDS a b c"), "lacks x, y, z"),
        "garbage.pcd": (bytes(range(256)) * 8, "not a PCD file"),
        "letters.pcd": (ascii.replace(b"\n1", b"\nabc", 1), "bad values in field"),
    }
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PointCloudFileError, match=message):
            hsurf.read(tmp_path / name)


# --- NumPy and .bin --------------------------------------------------------------------------

def test_npy_plain_and_structured(tmp_path):
    points, normals = cloud(30)
    np.save(tmp_path / "four.npy", np.hstack([points, np.ones((30, 1))]))
    back, attributes = hsurf.read(tmp_path / "four.npy")
    np.testing.assert_array_equal(back, points)
    assert list(attributes) == ["column_3"]
    rec = np.zeros(30, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("nx", "f4"), ("ny", "f4"),
                              ("nz", "f4"), ("intensity", "u2")])
    for i, k in enumerate("xyz"):
        rec[k] = points[:, i]
    for i, k in enumerate(("nx", "ny", "nz")):
        rec[k] = normals[:, i]
    rec["intensity"] = np.arange(30)
    np.save(tmp_path / "rec.npy", rec)
    back, attributes = hsurf.read(tmp_path / "rec.npy")
    np.testing.assert_array_equal(back, points)
    np.testing.assert_array_equal(attributes["normals"], normals)
    np.testing.assert_array_equal(attributes["intensity"], np.arange(30))
    np.save(tmp_path / "flat.npy", np.zeros(9))
    with pytest.raises(PointCloudFileError, match="expected a numeric"):
        hsurf.read(tmp_path / "flat.npy")
    (tmp_path / "cut.npy").write_bytes((tmp_path / "rec.npy").read_bytes()[:-50])
    with pytest.raises(PointCloudFileError, match="cut.npy"):
        hsurf.read(tmp_path / "cut.npy")
    hsurf.write(tmp_path / "scan.las", points)  # a LAS file given the wrong extension
    (tmp_path / "scan.las").rename(tmp_path / "scan.npy")
    with pytest.raises(PointCloudFileError, match="scan.npy: not a NumPy .npy file"):
        hsurf.read(tmp_path / "scan.npy")


def test_bin_columns(tmp_path):
    gen = np.random.default_rng(3)
    five = gen.normal(size=(21, 5)).astype(np.float32)  # 420 bytes: not a multiple of 16
    five.tofile(tmp_path / "nu.bin")
    with pytest.raises(PointCloudFileError, match="fits 3, 5, 7 columns"):
        hsurf.read(tmp_path / "nu.bin")
    points, attributes = hsurf.read(tmp_path / "nu.bin", columns=5)
    np.testing.assert_array_equal(points, five[:, :3])
    np.testing.assert_array_equal(attributes["ring"], five[:, 4])
    np.testing.assert_array_equal(attributes["_viewpoint"], [0, 0, 0])
    hsurf.write(tmp_path / "back.bin", points, None, attributes)
    assert (tmp_path / "back.bin").read_bytes() == (tmp_path / "nu.bin").read_bytes()
    hsurf.write(tmp_path / "xyz.bin", points)  # KITTI layout, intensity 0
    assert (tmp_path / "xyz.bin").stat().st_size == 21 * 16
    with pytest.raises(PointCloudFileError, match="cannot store normals"):
        hsurf.write(tmp_path / "n.bin", points, np.zeros((21, 3)))
    with pytest.raises(InputError, match="columns"):
        hsurf.read(tmp_path / "nu.bin", columns=2)


# --- LAS from other sources -------------------------------------------------------------------

def test_las_from_other_formats_maps_standard_dimensions(tmp_path):
    points, normals = cloud(80, offset=UTM)
    gen = np.random.default_rng(4)
    attributes = {
        "red": gen.integers(0, 65536, 80).astype(np.uint16),
        "green": gen.integers(0, 256, 80).astype(np.uint8),
        "blue": np.zeros(80, dtype=np.float64),               # whole numbers: fits uint16
        "intensity": gen.random(80).astype(np.float32),       # KITTI-like: not a whole number
        "classification": gen.integers(0, 20, 80).astype(np.int64),
        "curvature": gen.random(80).astype(np.float32),
        "velocity": gen.random((80, 3)),
    }
    for suffix in (".las", ".laz"):
        hsurf.write(tmp_path / f"o{suffix}", points, normals, attributes)
        back, got = hsurf.read(tmp_path / f"o{suffix}")
        header = got[io.LAS_SOURCE].header
        assert header.point_format.id == 7 and str(header.version) == "1.4"
        assert np.abs(back - points).max() <= header.scales.max() / 2 + 1e-9
        for key in ("red", "green", "blue", "classification"):
            np.testing.assert_array_equal(got[key], attributes[key])
        np.testing.assert_array_equal(got["intensity_extra"], attributes["intensity"])
        np.testing.assert_array_equal(got["curvature"], attributes["curvature"])
        np.testing.assert_array_equal(got["velocity"], attributes["velocity"])
        np.testing.assert_array_equal(got["normals"], normals)
    with pytest.raises(InputError, match="NaN"):
        hsurf.write(tmp_path / "nan.las", np.full((3, 3), np.nan))


def test_bad_las_files(tmp_path):
    points, _ = cloud(500)
    hsurf.write(tmp_path / "good.las", points)
    raw = (tmp_path / "good.las").read_bytes()
    record = hsurf.read(tmp_path / "good.las")[1][io.LAS_SOURCE].record.array.dtype.itemsize
    cases = {
        "short.las": raw[:-record * 100],
        "cut.las": raw[:-7],
        "header.las": raw[:150],
        "garbage.las": bytes(range(256)) * 4,
        # LAS 1.4: the 64-bit point count at byte 247 claims 10^12 points.
        "lying.las": raw[:247] + struct.pack("<Q", 10**12) + raw[255:],
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PointCloudFileError, match=name):
            hsurf.read(tmp_path / name)


def test_las_record_counts_beyond_the_file_fail_at_once(tmp_path):
    """laspy loops over a header's VLR count: 10^8 of them took minutes before this check."""
    points, _ = cloud(500)
    hsurf.write(tmp_path / "good.las", points)
    raw = (tmp_path / "good.las").read_bytes()
    cases = {
        "vlrs.las": (raw[:100] + struct.pack("<I", 10**8) + raw[104:], "variable-length"),
        "evlrs.las": (raw[:235] + struct.pack("<QI", len(raw), 3) + raw[247:], "extended"),
    }
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        start = time.monotonic()
        with pytest.raises(PointCloudFileError, match=f"{name}: truncated or corrupt.*{message}"):
            hsurf.read(tmp_path / name)
        assert time.monotonic() - start < 5


def test_damaged_laz_is_a_file_error(tmp_path):
    points, _ = cloud(20_000)
    hsurf.write(tmp_path / "good.laz", points)
    raw = (tmp_path / "good.laz").read_bytes()
    (tmp_path / "cut.laz").write_bytes(raw[: len(raw) * 2 // 3])
    flipped = bytearray(raw)
    for i in range(len(raw) // 2, len(raw) // 2 + 64):
        flipped[i] ^= 0xFF
    (tmp_path / "flipped.laz").write_bytes(bytes(flipped))
    for name in ("cut.laz", "flipped.laz"):
        try:
            got, _ = hsurf.read(tmp_path / name)
        except PointCloudFileError as exc:
            assert name in str(exc)
        else:  # the decoder may not notice flipped bytes; it must not make up points then
            assert name == "flipped.laz" and len(got) == len(points)


def test_laz_decoder_panic_is_a_file_error_in_every_path(tmp_path, pca_model_bytes, capsys):
    """A damaged LAZ chunk table makes lazrs panic (pyo3's PanicException, a BaseException):
    one PointCloudFileError in hsurf.read, the out-of-core path and tiles (not retried, and
    not a PicklingError), and a one-line CLI error."""
    from hsurf.distributed import process_tiles
    from hsurf.scene import process_las

    laspy = pytest.importorskip("laspy")
    laspy.read(shared_data("las", "autzen_trim.las")).write(tmp_path / "good.laz")
    raw = bytearray((tmp_path / "good.laz").read_bytes())
    with laspy.open(tmp_path / "good.laz") as reader:
        start = reader.header.offset_to_point_data
    table = struct.unpack_from("<q", raw, start)[0]
    raw[table + 8: table + 40] = b"\xff" * 32  # chunk entries of absurd sizes
    folder = tmp_path / "tiles"
    folder.mkdir()
    bad = folder / "bad.laz"
    bad.write_bytes(bytes(raw))
    message = "bad.laz: not a readable LAS/LAZ file: the LAZ decoder failed on damaged data"
    with pytest.raises(PointCloudFileError, match=message):
        hsurf.read(bad)
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    engine = hsurf.Engine(tmp_path / "m.onnx", threads=1)
    with pytest.raises(PointCloudFileError, match=message):
        process_las(bad, tmp_path / "o.las", engine)
    summary = process_tiles(folder, tmp_path / "out", model=tmp_path / "m.onnx", workers=1)
    (failure,) = summary.failed
    assert failure.attempts == 1 and message in failure.error, failure.error
    assert cli.main(["normals", str(bad), "-o", str(tmp_path / "c.las"), "--model",
                     str(tmp_path / "m.onnx"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("hsurf: error: ") and message in err[-1]
    assert "Traceback" not in "\n".join(err)
    assert not (tmp_path / "o.las").exists() and not (tmp_path / "c.las").exists()


def _las_with_extras(path, laspy, point_format=6, normals_type=None, n=3000):
    """A small LAS 1.4 file with no_data-marked extra bytes, a 3-element array of three
    scales and, with `normals_type`, NormalX/Y/Z of that type already there."""
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    params = [laspy.ExtraBytesParams("height", "f8", no_data=[-9999.0]),
              laspy.ExtraBytesParams("count", "u2", no_data=[65535]),
              laspy.ExtraBytesParams("triple", "3i2", scales=[0.1, 0.2, 0.5],
                                     offsets=[0.0, 0.0, 0.0])]
    if normals_type is not None:
        params += [laspy.ExtraBytesParams(name, normals_type) for name in
                   ("NormalX", "NormalY", "NormalZ")]
    header.add_extra_dims(params)
    record = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    gen = np.random.default_rng(0)
    for axis in "XYZ":
        record.array[axis] = gen.integers(0, 3000, n)
    record.array["height"] = np.where(np.arange(n) % 5 == 0, -9999.0, 1.0)
    record.array["count"] = np.where(np.arange(n) % 5 == 0, 65535, 3)
    record.array["triple"] = 20000
    laspy.LasData(header, record).write(path)
    return record


def _descriptors(path, laspy):
    vlr = laspy.read(path).header.vlrs.get("ExtraBytesVlr")[0]
    return {item.name: bytes(item) for item in vlr.extra_bytes_structs}


def test_las_extra_bytes_survive_normals_in_every_path(tmp_path, pca_model_bytes):
    """Adding the normal dimensions keeps the others' Extra Bytes descriptors (no_data, min,
    max) bit for bit; integer NormalX/Y/Z are replaced by float32 ones instead of truncating
    the normals to 0; an extra dimension of elements with different scales comes back
    unchanged through hsurf.read and hsurf.write."""
    from hsurf.scene import process_las

    laspy = pytest.importorskip("laspy")
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    engine = hsurf.Engine(tmp_path / "m.onnx", threads=1)
    source = tmp_path / "in.las"
    record = _las_with_extras(source, laspy, normals_type="i2")
    before = _descriptors(source, laspy)
    points, attributes = hsurf.read(source)
    hsurf.write(tmp_path / "same.las", points, attributes=attributes)
    outputs = {"same.las": None}
    normals = np.tile(np.float32([0.6, 0.0, 0.8]), (len(points), 1))
    hsurf.write(tmp_path / "api.las", points, normals, attributes)
    outputs["api.las"] = normals
    for name in ("scene.las", "scene.laz"):
        process_las(source, tmp_path / name, engine)
        outputs[name] = True
    for name, expect in outputs.items():
        back = laspy.read(tmp_path / name)
        for field in ("height", "count", "triple", "X", "Y", "Z"):
            np.testing.assert_array_equal(back.points.array[field], record.array[field],
                                          err_msg=f"{name}: {field}")
        got = _descriptors(tmp_path / name, laspy)
        for dim in (b"height", b"count", b"triple"):
            assert got[dim] == before[dim], (name, dim)
        if expect is None:
            continue
        stored = np.column_stack([np.asarray(back[d]) for d in ("NormalX", "NormalY",
                                                                 "NormalZ")])
        assert back.point_format.dimension_by_name("NormalX").dtype == np.float32, name
        np.testing.assert_allclose(np.linalg.norm(stored, axis=1), 1.0, rtol=1e-5,
                                   err_msg=name)
        if isinstance(expect, np.ndarray):
            np.testing.assert_array_equal(stored, expect)


def test_laz_of_point_formats_9_and_10_with_scanner_channels_is_refused(tmp_path,
                                                                        pca_model_bytes):
    """lazrs garbles the wave packet fields of formats 9/10 when a scanner channel is not 0:
    refused before any work (.las is fine, and so is channel 0 only)."""
    from hsurf.scene import process_las

    laspy = pytest.importorskip("laspy")
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    engine = hsurf.Engine(tmp_path / "m.onnx", threads=1)
    header = laspy.LasHeader(point_format=10, version="1.4")
    record = laspy.ScaleAwarePointRecord.zeros(2000, header=header)
    gen = np.random.default_rng(1)
    for axis in "XYZ":
        record.array[axis] = gen.integers(0, 3000, 2000)
    las = laspy.LasData(header, record)
    las.write(tmp_path / "channel0.las")
    las.scanner_channel = np.arange(2000) % 2
    las.wavepacket_offset = np.arange(2000, dtype=np.uint64) * 256
    las.write(tmp_path / "channels.las")
    calls = []
    with pytest.raises(PointCloudFileError, match="o.laz: LAZ output of point format 10 with "
                                                  "scanner channels other than 0"):
        process_las(tmp_path / "channels.las", tmp_path / "o.laz", engine,
                    progress=lambda done, total: calls.append(done))
    assert not calls and not (tmp_path / "o.laz").exists()
    points, attributes = hsurf.read(tmp_path / "channels.las")
    with pytest.raises(InputError, match="would lose its wave packet fields"):
        hsurf.write(tmp_path / "w.laz", points, attributes=attributes)
    assert not list(tmp_path.glob("w*"))
    process_las(tmp_path / "channels.las", tmp_path / "o.las", engine)
    process_las(tmp_path / "channel0.las", tmp_path / "o0.laz", engine)
    assert laspy.read(tmp_path / "o0.laz").header.point_count == 2000
    # Several channels without wave packet data: lazrs keeps the zeros, so LAZ is fine.
    las.wavepacket_offset = np.zeros(2000, np.uint64)
    las.write(tmp_path / "nowave.las")
    process_las(tmp_path / "nowave.las", tmp_path / "nowave.laz", engine)
    back = laspy.read(tmp_path / "nowave.laz")
    np.testing.assert_array_equal(back.scanner_channel, np.arange(2000) % 2)


def test_a_point_count_reaching_into_the_extended_records_is_refused(tmp_path):
    """LAS 1.4 with an EVLR after the points: a header that declares more points than lie
    before the EVLR passed the file-size check and read the EVLR's bytes as points."""
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.evlrs = laspy.vlrs.vlrlist.VLRList([laspy.VLR(
        user_id="test", record_id=1, description="", record_data=bytes(40_000))])
    las = laspy.LasData(header)
    gen = np.random.default_rng(0)
    las.x, las.y, las.z = gen.uniform(0, 30, (3, 3000))
    las.write(tmp_path / "ok.las")
    raw = bytearray((tmp_path / "ok.las").read_bytes())
    assert len(hsurf.read(tmp_path / "ok.las")[0]) == 3000
    struct.pack_into("<Q", raw, 247, 3500)  # the 64-bit point count
    (tmp_path / "lying.las").write_bytes(bytes(raw))
    with pytest.raises(PointCloudFileError, match="lying.las: lying header: it declares 3500 "
                                                  "points .* its extended records begin"):
        hsurf.read(tmp_path / "lying.las")


@pytest.mark.parametrize("field, value, message", [
    (131, 0.0, "X scale 0 and offset 0 must be finite, the scale non-zero"),
    (139, float("nan"), "Y scale nan"),
    (155, float("inf"), "X scale 0.001 and offset inf"),
    (171, float("nan"), "Z scale 0.001 and offset nan"),
    (131, 1e300, "X scale 1e\\+300 makes coordinates overflow"),
])
def test_damaged_scales_and_offsets_are_refused_in_every_path(tmp_path, pca_model_bytes, field,
                                                            value, message):
    """A NaN or infinite scale or offset gave a traceback, a scale of 0 wrote normals of a
    cloud whose x were all equal, and 1e300 was called too few points."""
    laspy = pytest.importorskip("laspy")
    from hsurf.distributed import process_tiles
    from hsurf.scene import process_las

    las = laspy.LasData(laspy.LasHeader(point_format=1, version="1.2"))
    las.header.scales = [0.001, 0.001, 0.001]
    gen = np.random.default_rng(0)
    las.x, las.y, las.z = gen.uniform(0, 30, (3, 500))
    las.write(tmp_path / "good.las")
    raw = bytearray((tmp_path / "good.las").read_bytes())
    struct.pack_into("<d", raw, field, value)  # scales at 131/139/147, offsets at 155/163/171
    (tmp_path / "in").mkdir()
    bad = tmp_path / "in" / "bad.las"
    bad.write_bytes(bytes(raw))
    with pytest.raises(PointCloudFileError, match=f"bad.las: damaged header: its {message}"):
        hsurf.read(bad)
    model = pca_model_bytes(16)
    with pytest.raises(PointCloudFileError, match=message):
        process_las(bad, tmp_path / "out.las", hsurf.Engine(model, threads=1))
    summary = process_tiles(tmp_path / "in", tmp_path / "tiles", model=model, workers=1)
    (failure,) = summary.failed
    assert re.search(message, failure.error) and not (tmp_path / "out.las").exists()


def test_out_of_range_integers_and_garbled_npy_headers(tmp_path):
    pcd = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\n"
           "COUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
           "0 0 0 1\n1 1 1 -1\n")
    (tmp_path / "negative.pcd").write_text(pcd)
    with pytest.raises(PointCloudFileError, match="negative.pcd.*out of range"):
        hsurf.read(tmp_path / "negative.pcd")
    ply = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
           "property float z\nproperty uchar red\nend_header\n0 0 0 1\n1 1 1 300\n")
    (tmp_path / "wide.ply").write_text(ply)
    with pytest.raises(PointCloudFileError, match="wide.ply"):
        hsurf.read(tmp_path / "wide.ply")
    np.save(tmp_path / "good.npy", np.zeros((5, 3)))
    raw = (tmp_path / "good.npy").read_bytes()
    (tmp_path / "garbled.npy").write_bytes(raw.replace(b"(", b"\xff", 1))
    with pytest.raises(PointCloudFileError, match="garbled.npy"):
        hsurf.read(tmp_path / "garbled.npy")


# --- errors, atomic writes ---------------------------------------------------------------------

def test_read_errors(tmp_path):
    with pytest.raises(PointCloudFileError, match="no such file"):
        hsurf.read(tmp_path / "missing.ply")
    (tmp_path / "x.obj").write_text("v 1 2 3\n")
    with pytest.raises(PointCloudFileError, match="unknown point-cloud extension '.obj'"):
        hsurf.read(tmp_path / "x.obj")
    for suffix in (".xyz", ".ply", ".las", ".laz", ".pcd", ".npy", ".bin"):
        (tmp_path / f"empty{suffix}").write_bytes(b"")
        with pytest.raises(PointCloudFileError, match="empty"):
            hsurf.read(tmp_path / f"empty{suffix}")
    with pytest.raises(PointCloudFileError, match="not a regular file"):
        hsurf.read(tmp_path)
    assert issubclass(PointCloudFileError, OSError)


def test_write_errors(tmp_path):
    points, normals = cloud(10)
    with pytest.raises(PointCloudFileError, match="unknown output extension"):
        hsurf.write(tmp_path / "a.obj", points)
    with pytest.raises(PointCloudFileError, match="does not exist"):
        hsurf.write(tmp_path / "no" / "a.ply", points)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        hsurf.write(tmp_path / "a.ply", points[:, :2])
    with pytest.raises(InputError, match="normals must have shape"):
        hsurf.write(tmp_path / "a.ply", points, normals[:5])
    with pytest.raises(InputError, match="attribute 'bad'"):
        hsurf.write(tmp_path / "a.ply", points, None, {"bad": np.zeros(3)})
    with pytest.raises(InputError, match="no option"):
        hsurf.write(tmp_path / "a.ply", points, encoding="ascii")
    assert list(tmp_path.iterdir()) == []


def test_long_output_names(tmp_path):
    """The temporary name beside the target must stay a valid name: 240 characters is."""
    points, normals = cloud(50)
    target = tmp_path / ("a" * 240 + ".ply")
    io.check_output(target)
    hsurf.write(target, points, normals)
    np.testing.assert_array_equal(hsurf.read(target)[0], points)
    assert [p.name for p in tmp_path.iterdir()] == [target.name]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
def test_output_folder_where_no_file_can_be_made():
    # /proc refuses new files even to root, which ignores permission bits.
    with pytest.raises(PointCloudFileError, match="cannot create a file in /proc"):
        io.check_output("/proc/normals.ply")


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failing_write_leaves_no_partial_file(tmp_path, monkeypatch, error):
    from hsurf.io import formats, ply

    points, normals = cloud(1000)
    target = tmp_path / "out.ply"
    target.write_bytes(b"old contents")

    def broken(path, *args, **kwargs):
        with open(path, "wb") as handle:
            handle.write(b"ply\nformat binary_little_endian 1.0\n")  # half a file...
        raise error("disk on fire")

    monkeypatch.setitem(formats._BY_SUFFIX, ".ply",
                        formats.Format("PLY", (".ply",), ply.read_ply, broken))
    expected = PointCloudFileError if error is RuntimeError else KeyboardInterrupt
    with pytest.raises(expected):
        hsurf.write(target, points, normals)
    assert target.read_bytes() == b"old contents"
    assert leftovers(tmp_path, "out.ply") == []
    with pytest.raises(expected):
        hsurf.write(tmp_path / "new.ply", points, normals)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]


def test_written_files_have_normal_permissions(tmp_path):
    hsurf.write(tmp_path / "p.ply", cloud(5)[0])
    assert (tmp_path / "p.ply").stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


# --- real files in ../shared/data ---------------------------------------------------------------

LAS_FILES = ["autzen_trim.las", "simple1_4.las", "vegetation_1_3.las", "lone-star.laz",
             "simple.las"]


@pytest.mark.parametrize("name", LAS_FILES)
def test_real_las_keeps_every_dimension_and_header_field(tmp_path, name):
    laspy = pytest.importorskip("laspy")
    source = shared_data("las", name)
    points, attributes = hsurf.read(source)
    original = laspy.read(str(source))
    assert points.dtype == np.float64
    np.testing.assert_array_equal(points[:, 0], original.x)  # scaled, full precision
    normals = np.random.default_rng(0).normal(size=points.shape).astype(np.float32)
    for suffix in (".las", ".laz"):
        out = tmp_path / f"out{suffix}"
        hsurf.write(out, points, normals, attributes)
        written = laspy.read(str(out))
        assert written.header.are_points_compressed == (suffix == ".laz")
        assert written.header.point_format.id == original.header.point_format.id
        assert written.header.version == original.header.version
        np.testing.assert_array_equal(written.header.scales, original.header.scales)
        np.testing.assert_array_equal(written.header.offsets, original.header.offsets)
        for field in ("system_identifier", "generating_software", "file_source_id", "uuid"):
            assert getattr(written.header, field) == getattr(original.header, field), field
        if original.header.creation_date is not None:  # laspy writes a missing date as today
            assert written.header.creation_date == original.header.creation_date
        assert written.header.global_encoding.value == original.header.global_encoding.value
        assert len(written.points) == len(original.points)
        for dim in original.point_format.dimension_names:
            np.testing.assert_array_equal(np.asarray(written[dim]), np.asarray(original[dim]),
                                          err_msg=dim)
        for field in original.points.array.dtype.names:  # raw bytes, bit-exact
            np.testing.assert_array_equal(written.points.array[field],
                                          original.points.array[field], err_msg=field)
        original_vlrs = [(v.user_id, v.record_id) for v in original.header.vlrs]
        written_vlrs = [(v.user_id, v.record_id) for v in written.header.vlrs]
        assert written_vlrs[:len(original_vlrs)] == original_vlrs
        if original.header.evlrs:
            assert len(written.header.evlrs) == len(original.header.evlrs)
        for i, dim in enumerate(("NormalX", "NormalY", "NormalZ")):
            assert written[dim].dtype == np.float32
            np.testing.assert_array_equal(written[dim], normals[:, i])
        back, again = hsurf.read(out)
        np.testing.assert_array_equal(back, points)
        np.testing.assert_array_equal(again["normals"], normals)
        for key, value in attributes.items():
            if not key.startswith("_"):
                np.testing.assert_array_equal(again[key], value, err_msg=key)


def test_real_las_write_back_after_rewrite_adds_no_dimensions(tmp_path):
    points, attributes = hsurf.read(shared_data("las", "simple.las"))
    normals = np.tile(np.float32([0, 0, 1]), (len(points), 1))
    hsurf.write(tmp_path / "a.las", points, normals, attributes)
    again_points, again = hsurf.read(tmp_path / "a.las")
    hsurf.write(tmp_path / "b.las", again_points, -normals, again)
    final_points, final = hsurf.read(tmp_path / "b.las")
    dims = final[io.LAS_SOURCE].header.point_format.dimension_names
    assert list(dims).count("NormalX") == 1
    np.testing.assert_array_equal(final["normals"], -normals)
    np.testing.assert_array_equal(final_points, points)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz", ".npy"])
def test_real_las_to_other_formats(tmp_path, suffix):
    points, attributes = hsurf.read(shared_data("las", "vegetation_1_3.las"))
    hsurf.write(tmp_path / f"v{suffix}", points, None, attributes)
    back, got = hsurf.read(tmp_path / f"v{suffix}")
    np.testing.assert_array_equal(back, points)  # survey coordinates at full precision
    if suffix in (".ply", ".pcd"):
        np.testing.assert_array_equal(got["gps_time"], attributes["gps_time"])
        np.testing.assert_array_equal(got["intensity"], attributes["intensity"])


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_real_pcd_round_trips(tmp_path, encoding):
    source = shared_data("indoor", "redwood_fragment.pcd")
    points, attributes = hsurf.read(source)
    assert points.shape == (113662, 3)
    assert set(attributes) >= {"normals", "rgb", "curvature"}
    hsurf.write(tmp_path / "r.pcd", points, None, attributes, encoding=encoding)
    back, got = hsurf.read(tmp_path / "r.pcd")
    np.testing.assert_array_equal(back, points)
    for key in ("normals", "rgb", "curvature"):
        np.testing.assert_array_equal(got[key].view(np.uint8), attributes[key].view(np.uint8))
    if encoding == "binary":  # same fields and order as the source: the same bytes back
        assert (tmp_path / "r.pcd").stat().st_size >= source.stat().st_size - 64


def test_real_pcd_to_ply_and_las(tmp_path):
    points, attributes = hsurf.read(shared_data("indoor", "redwood_fragment.pcd"))
    hsurf.write(tmp_path / "r.ply", points, None, attributes)
    back, got = hsurf.read(tmp_path / "r.ply")
    np.testing.assert_array_equal(back, points)
    np.testing.assert_array_equal(got["normals"], attributes["normals"])
    hsurf.write(tmp_path / "r.laz", points, None, attributes)
    back, got = hsurf.read(tmp_path / "r.laz")
    assert np.abs(back - points).max() < 1e-8
    np.testing.assert_array_equal(got["curvature"], attributes["curvature"])


@pytest.mark.parametrize("folder, name, columns", [
    ("lidar", "kitti_000000_full.bin", 4),
    ("lidar", "kitti_000001_full.bin", 4),
    ("lidar", "nuscenes_sweep_a.bin", 5),
    ("indoor", "scannet_scene0000_00.bin", 6),
])
def test_real_bin_round_trips_byte_for_byte(tmp_path, folder, name, columns):
    source = shared_data(folder, name)
    points, attributes = hsurf.read(source, columns=columns)
    assert len(points) == source.stat().st_size // (4 * columns)
    hsurf.write(tmp_path / "back.bin", points, None, attributes)
    assert (tmp_path / "back.bin").read_bytes() == source.read_bytes()
    hsurf.write(tmp_path / "scan.ply", points, None, attributes)
    back, got = hsurf.read(tmp_path / "scan.ply")
    np.testing.assert_array_equal(back, points)
    for key in attributes:
        if not key.startswith("_"):
            np.testing.assert_array_equal(got[key], attributes[key])


# --- Open3D (optional) ---------------------------------------------------------------------------

def _open3d():
    try:
        import open3d
    except (ImportError, OSError) as exc:
        pytest.skip(f"Open3D is not usable here ({exc}); interop is tested where it is installed")
    return open3d


def test_without_open3d_interop_names_the_package(monkeypatch):
    import sys

    from hsurf import interop

    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` fail
    with pytest.raises(hsurf.MissingDependencyError, match="pip install open3d"):
        interop.to_open3d(np.zeros((3, 3)))


def test_open3d_interop_checks_its_input_before_needing_open3d(monkeypatch):
    """Shapes are checked first (a wrong call is reported as such wherever it runs), and
    from_open3d reads any object with Open3D's PointCloud interface."""
    import sys
    from types import SimpleNamespace

    from hsurf import interop

    monkeypatch.setitem(sys.modules, "open3d", None)
    with pytest.raises(InputError, match=r"points must have shape \(N, 3\), got \(3, 2\)"):
        interop.to_open3d(np.zeros((3, 2)))
    with pytest.raises(InputError, match=r"normals must have shape \(3, 3\), got \(2, 3\)"):
        interop.to_open3d(np.zeros((3, 3)), normals=np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"colors must have shape \(3, 3\), got \(3,\)"):
        interop.to_open3d(np.zeros((3, 3)), colors=np.zeros(3))
    with pytest.raises(InputError, match="expected an open3d.geometry.PointCloud, got ndarray"):
        interop.from_open3d(np.zeros((3, 3)))
    points, normals = cloud(5)
    colours = np.linspace(0, 1, 15).reshape(5, 3)
    duck = SimpleNamespace(points=points.tolist(), normals=normals.tolist(),
                           colors=colours.tolist(), has_normals=lambda: True,
                           has_colors=lambda: False)
    back, attributes = interop.from_open3d(duck)
    assert back.dtype == np.float64 and back.flags.writeable
    np.testing.assert_array_equal(back, points)
    assert attributes["normals"].dtype == np.float32 and "colors" not in attributes
    np.testing.assert_array_equal(attributes["normals"], normals)
    duck.has_colors = lambda: True
    np.testing.assert_array_equal(interop.from_open3d(duck)[1]["colors"], colours)
    bare = interop.from_open3d(SimpleNamespace(points=np.zeros((0, 3))))
    assert bare[0].shape == (0, 3) and bare[1] == {}


def test_open3d_interop(pca_model_bytes):
    o3d = _open3d()
    from hsurf import interop

    points, normals = cloud(400)
    colours = np.random.default_rng(1).random((400, 3))
    pcd = interop.to_open3d(points, normals, colours)
    assert isinstance(pcd, o3d.geometry.PointCloud) and pcd.has_normals()
    back, attributes = interop.from_open3d(pcd)
    np.testing.assert_array_equal(back, points)
    np.testing.assert_array_equal(attributes["normals"], normals)
    np.testing.assert_array_equal(attributes["colors"], colours)
    engine = hsurf.Engine(pca_model_bytes(16), threads=1)
    np.testing.assert_array_equal(engine.estimate(pcd), engine.estimate(points))
    result = interop.estimate_open3d(pcd, engine=engine)
    assert isinstance(result, o3d.geometry.PointCloud) and result is not pcd
    np.testing.assert_allclose(np.asarray(result.normals), engine.estimate(points), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(result.colors), colours)
    assert not interop.from_open3d(o3d.geometry.PointCloud())[0].size


# --- written values that a wrong conversion would change (gaps found by mutation testing) ------

def test_ascii_pcd_writes_packed_colours_as_pcl_integers(tmp_path):
    """PCL's convention: packed rgb/rgba as the unsigned 32-bit integer, also where its bits
    are a float NaN (alpha 255 with red >= 128)."""
    points, _ = cloud(3)
    rgba = np.array([0xFF8040FF, 0x00102030, 5], np.uint32).view(np.float32)
    hsurf.write(tmp_path / "c.pcd", points, attributes={"rgba": rgba}, encoding="ascii")
    rows = (tmp_path / "c.pcd").read_text().splitlines()[-3:]
    assert [row.split()[-1] for row in rows] == ["4286595327", "1056816", "5"]
    _, attributes = hsurf.read(tmp_path / "c.pcd")
    np.testing.assert_array_equal(attributes["rgba"].view(np.uint32), rgba.view(np.uint32))


def test_short_vectors_in_columns_3_to_5_are_not_taken_for_normals(tmp_path):
    """x y z r g b with colours in 0..1: columns 3..5 stay attributes, values unchanged."""
    points, _ = cloud(20)
    table = np.column_stack([points, np.full((20, 3), 0.2)])
    for name in ("c.npy", "c.xyz"):
        path = tmp_path / name
        if name.endswith(".npy"):
            np.save(path, table)
        else:
            np.savetxt(path, table)
        _, attributes = hsurf.read(path)
        assert "normals" not in attributes, name
        for j in (3, 4, 5):
            np.testing.assert_array_equal(attributes[f"column_{j}"], table[:, j])


def test_wide_integers_and_range_limits_keep_their_values(tmp_path):
    """int64 beyond 32 bits in PLY; the top of a LAS dimension's range stays in the standard
    field (not moved to <name>_extra)."""
    points, _ = cloud(3)
    ids = np.array([2**40, -(2**40), 5], np.int64)
    hsurf.write(tmp_path / "w.ply", points, attributes={"ids": ids})
    np.testing.assert_array_equal(hsurf.read(tmp_path / "w.ply")[1]["ids"], ids)
    limits = {"intensity": np.array([0, 65535, 7], np.uint16),
              "classification": np.array([0, 255, 3], np.uint8)}
    hsurf.write(tmp_path / "w.las", points * 10, attributes=limits)
    _, attributes = hsurf.read(tmp_path / "w.las")
    assert not [name for name in attributes if name.endswith("_extra")]
    for name, values in limits.items():
        np.testing.assert_array_equal(attributes[name], values)


def test_structured_npy_fields(tmp_path):
    """Numeric and bool fields become attributes, a (k,)-shaped field an (N, k) one; strings
    are left out; nx and ny without nz are attributes, not normals; the shape and the
    fields x, y, z are checked."""
    fields = [("x", "f8"), ("y", "f4"), ("z", "i4"), ("nx", "f4"), ("ny", "f4"),
              ("rgb", "u1", (3,)), ("tag", "U4"), ("ok", "?"), ("m", "f4", (2, 2))]
    table = np.zeros(4, dtype=fields)
    table["x"], table["z"], table["nx"] = [0.5, 1, 2, 3], [7, 8, 9, 10], 0.25
    table["rgb"] = np.arange(12).reshape(4, 3)
    table["ok"] = [True, False, True, True]
    np.save(tmp_path / "s.npy", table)
    points, attributes = hsurf.read(tmp_path / "s.npy")
    assert points.dtype == np.float64
    np.testing.assert_array_equal(points[:, 0], [0.5, 1, 2, 3])
    np.testing.assert_array_equal(points[:, 2], [7, 8, 9, 10])
    assert list(attributes) == ["nx", "ny", "rgb", "ok"]
    np.testing.assert_array_equal(attributes["nx"], 0.25)
    np.testing.assert_array_equal(attributes["rgb"], np.arange(12).reshape(4, 3))
    np.testing.assert_array_equal(attributes["ok"], table["ok"])
    np.save(tmp_path / "grid.npy", np.zeros((2, 2), dtype=[(c, "f8") for c in "xyz"]))
    with pytest.raises(PointCloudFileError, match=r"grid.npy: .* needs shape \(N,\)"):
        hsurf.read(tmp_path / "grid.npy")
    np.save(tmp_path / "flat.npy", np.zeros(3, dtype=[("x", "f8"), ("y", "f8"), ("h", "f8")]))
    with pytest.raises(PointCloudFileError, match=r"flat.npy: .*fields \('x', 'y', 'h'\)"):
        hsurf.read(tmp_path / "flat.npy")


def test_structured_npy_odd_fields(tmp_path):
    """Big-endian fields come back in native order (so colours convert as usual); a (0,)
    field is left out; x, y, z must be one number each; nx, ny, nz of shape (2,) are not
    normals but (N, 2) attributes."""
    table = np.zeros(3, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", ">u2"),
                               ("green", ">u2"), ("blue", ">u2"), ("none", "f4", (0,))])
    table["x"] = [1, 2, 3]
    for name in ("red", "green", "blue"):
        table[name] = [0, 257, 65535]
    np.save(tmp_path / "big.npy", table)
    points, attributes = hsurf.read(tmp_path / "big.npy")
    np.testing.assert_array_equal(points[:, 0], [1, 2, 3])
    assert list(attributes) == ["red", "green", "blue"]
    assert attributes["red"].dtype == np.dtype("=u2")
    hsurf.write(tmp_path / "big.ply", points, attributes=attributes)
    np.testing.assert_array_equal(hsurf.read(tmp_path / "big.ply")[1]["red"],
                                  np.array([0, 1, 255], np.uint8))
    wide = np.zeros(3, dtype=[("x", "f8", (2,)), ("y", "f8"), ("z", "f8")])
    np.save(tmp_path / "wide.npy", wide)
    with pytest.raises(PointCloudFileError, match=r"wide.npy: fields x, y, z must hold one "
                                                  r"real number each; x is \('<f8', \(2,\)\)"):
        hsurf.read(tmp_path / "wide.npy")
    pairs = np.zeros(3, dtype=[(c, "f8") for c in "xyz"] + [(c, "f4", (2,))
                                                            for c in ("nx", "ny", "nz")])
    np.save(tmp_path / "pairs.npy", pairs)
    _, got = hsurf.read(tmp_path / "pairs.npy")
    assert "normals" not in got and got["nx"].shape == (3, 2)


def test_structured_npy_normals_are_float32(tmp_path):
    fields = [(c, "f8") for c in ("x", "y", "z", "nx", "ny", "nz")]
    table = np.zeros(3, dtype=fields)
    table["x"], table["nz"] = [0.0, 1.0, 2.0], 1.0
    np.save(tmp_path / "s.npy", table)
    normals = hsurf.read(tmp_path / "s.npy")[1]["normals"]
    assert normals.dtype == np.float32
    np.testing.assert_array_equal(normals, np.tile(np.float32([0, 0, 1]), (3, 1)))


def test_organised_pcd_cut_to_fewer_points_is_written_unorganised(tmp_path):
    """A 4 x 3 organised cloud cut to 6 points: WIDTH 6, HEIGHT 1, and it reads back."""
    points, _ = cloud(12)
    header = ("VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 4\n"
              "HEIGHT 3\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 12\nDATA ascii\n")
    rows = "\n".join(" ".join(str(float(v)) for v in row) for row in points)
    (tmp_path / "o.pcd").write_text(header + rows + "\n")
    read, attributes = hsurf.read(tmp_path / "o.pcd")
    assert attributes["_pcd_size"] == (4, 3)
    hsurf.write(tmp_path / "six.pcd", read[:6], attributes=attributes)
    back, again = hsurf.read(tmp_path / "six.pcd")
    np.testing.assert_array_equal(back, read[:6])
    assert again["_pcd_size"] == (6, 1)


def test_las_written_with_its_source_alone_keeps_every_dimension(tmp_path):
    """attributes={"_las": source}: the dimensions come from the source's raw records."""
    src = shared_data("las", "simple.las")
    points, attributes = hsurf.read(src)
    hsurf.write(tmp_path / "w.las", points, attributes={io.LAS_SOURCE: attributes[io.LAS_SOURCE]})
    _, back = hsurf.read(tmp_path / "w.las")
    for name in ("intensity", "classification", "gps_time", "return_number", "red"):
        np.testing.assert_array_equal(back[name], attributes[name], err_msg=name)


def test_csv_is_written_with_commas(tmp_path):
    """Spreadsheets and pandas read .csv by its commas (hsurf reads either)."""
    points, normals = cloud(5)
    hsurf.write(tmp_path / "c.csv", points, normals)
    lines = (tmp_path / "c.csv").read_text().splitlines()
    assert lines[0].replace(" ", "") == lines[0] and lines[0].count(",") == 5
    assert all(line.count(",") == 5 and " " not in line for line in lines[1:])


def test_bin_column_layouts(tmp_path):
    """A 6-column scan (ScanNet-style, world frame) has no sensor viewpoint; 12 columns read
    and written back keep their order, byte for byte."""
    rows = np.random.default_rng(3).random((10, 12)).astype("<f4")
    rows[:, :6].tofile(tmp_path / "six.bin")
    assert "_viewpoint" not in hsurf.read(tmp_path / "six.bin", columns=6)[1]
    rows.tofile(tmp_path / "twelve.bin")
    points, attributes = hsurf.read(tmp_path / "twelve.bin", columns=12)
    hsurf.write(tmp_path / "back.bin", points, attributes=attributes)
    assert (tmp_path / "back.bin").read_bytes() == (tmp_path / "twelve.bin").read_bytes()


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".las"])  # the formats that keep attributes
def test_a_non_numeric_attribute_is_an_input_error(tmp_path, suffix):
    with pytest.raises(InputError, match="must be numeric"):
        hsurf.write(tmp_path / f"o{suffix}", np.zeros((3, 3)), None,
                    {"label": np.array(list("abc"))})
    assert not list(tmp_path.iterdir())


def test_nan_columns_are_not_normals():
    from hsurf.io._common import looks_like_normals

    assert not looks_like_normals(np.full((4, 3), np.nan))
    assert looks_like_normals(np.array([[0, 0, 1.0], [np.nan] * 3]))
