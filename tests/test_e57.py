"""E57 files: scans in file coordinates (poses, spherical scans, invalid points), the normals
extension, round trips, orientation towards each point's own scanner, damaged files."""

from __future__ import annotations

import signal
import sys

import numpy as np
import pytest

import hsurf
from hsurf import cli
from hsurf.errors import InputError, MissingDependencyError, PointCloudFileError

from conftest import noisy_sphere, shared_data

pye57 = pytest.importorskip("pye57", reason="E57 support needs pye57 (pip install 'hsurf[e57]')")
Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
libe57 = pye57.libe57


def _fields(n: int, seed: int, invalid: int = 0) -> dict[str, np.ndarray]:
    gen = np.random.default_rng(seed)
    fields = {axis: gen.normal(size=n) * 3 for axis in ("cartesianX", "cartesianY",
                                                         "cartesianZ")}
    fields["intensity"] = gen.random(n).astype(np.float32)
    for colour in ("colorRed", "colorGreen", "colorBlue"):
        fields[colour] = gen.integers(0, 256, n).astype(np.uint8)
    state = np.zeros(n, np.int8)
    state[n - invalid:] = 2
    fields["cartesianInvalidState"] = state
    return fields


def _local(fields: dict[str, np.ndarray]) -> np.ndarray:
    """pye57 stores cartesian coordinates as float32: the values the file holds."""
    xyz = np.column_stack([fields[a] for a in ("cartesianX", "cartesianY", "cartesianZ")])
    return xyz.astype(np.float32).astype(np.float64)


def _new_file(path, scans: bool = True):
    """A file written with libE57 itself: the root elements, and data3D unless `scans` is
    False. Returns the image file."""
    image = libe57.ImageFile(str(path), "w")
    image.extensionsAdd("", libe57.E57_V1_0_URI)
    root = image.root()
    root.set("formatName", libe57.StringNode(image, "ASTM E57 3D Imaging Data File"))
    root.set("guid", libe57.StringNode(image, "{test}"))
    root.set("versionMajor", libe57.IntegerNode(image, 1))
    root.set("versionMinor", libe57.IntegerNode(image, 0))
    if scans:
        root.set("data3D", libe57.VectorNode(image, True))
    return image


def _add_scan(image, prototype: dict, columns: dict[str, np.ndarray], translation=None,
              rotation=None, colour_limits=None, intensity_limits=None):
    """One scan of the given prototype nodes and column values; a pose when `translation` or
    `rotation` (w, x, y, z) is given, ``colorLimits`` and ``intensityLimits`` (minimum,
    maximum) when asked."""
    scan = libe57.StructureNode(image)
    image.root()["data3D"].append(scan)
    scan.set("guid", libe57.StringNode(image, "{scan}"))
    if translation is not None or rotation is not None:
        pose = libe57.StructureNode(image)
        scan.set("pose", pose)
        for part, names, values in (("translation", "xyz", translation),
                                    ("rotation", "wxyz", rotation)):
            if values is not None:
                node = libe57.StructureNode(image)
                for name, value in zip(names, values, strict=True):
                    node.set(name, libe57.FloatNode(image, float(value)))
                pose.set(part, node)
    if colour_limits is not None:
        limits = libe57.StructureNode(image)
        for colour in ("colorRed", "colorGreen", "colorBlue"):
            limits.set(f"{colour}Minimum", libe57.IntegerNode(image, colour_limits[0]))
            limits.set(f"{colour}Maximum", libe57.IntegerNode(image, colour_limits[1]))
        scan.set("colorLimits", limits)
    if intensity_limits is not None:
        limits = libe57.StructureNode(image)
        for end, value in zip(("Minimum", "Maximum"), intensity_limits, strict=True):
            limits.set(f"intensity{end}", libe57.FloatNode(image, float(value)))
        scan.set("intensityLimits", limits)
    nodes = libe57.StructureNode(image)
    for name, node in prototype.items():
        nodes.set(name, node)
    points = libe57.CompressedVectorNode(image, nodes, libe57.VectorNode(image, True))
    scan.set("points", points)
    columns = {name: np.ascontiguousarray(values) for name, values in columns.items()}
    count = len(next(iter(columns.values())))
    buffers = libe57.VectorSourceDestBuffer()  # holds no reference: `columns` keeps them
    for name, values in columns.items():
        buffers.append(libe57.SourceDestBuffer(image, name, values, count, True, True))
    writer = points.writer(buffers)
    writer.write(count)
    writer.close()


def _spherical_file(path, rae: np.ndarray, translation) -> None:
    """One spherical scan (range, azimuth, elevation as doubles); every tenth point invalid."""
    image = _new_file(path)
    names = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
    prototype = {name: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_DOUBLE)
                 for name in names}
    prototype["sphericalInvalidState"] = libe57.IntegerNode(image, 0, 0, 2)
    columns = {name: rae[:, i] for i, name in enumerate(names)}
    columns["sphericalInvalidState"] = np.where(np.arange(len(rae)) % 10 == 9, 1, 0).astype(
        np.int8)
    _add_scan(image, prototype, columns, translation)
    image.close()


def test_scans_with_poses_and_invalid_points(tmp_path):
    """Two scans of another writer (pye57): rotation and translation applied (against scipy's
    quaternion rotation), invalid points left out, a field missing from one scan dropped."""
    first, second = _fields(120, seed=1, invalid=4), _fields(80, seed=2)
    del second["intensity"]
    quaternion = np.array([np.cos(0.4), 0.3, -0.2, np.sin(0.4)])
    quaternion /= np.linalg.norm(quaternion)
    writer = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    writer.write_scan_raw(first, rotation=quaternion, translation=np.array([1e5, 2e5, 30.0]))
    writer.write_scan_raw(second, translation=np.array([-5.0, 0.0, 1.0]))
    writer.close()
    points, attributes = hsurf.read(tmp_path / "two.e57")
    w, x, y, z = quaternion
    turn = Rotation.from_quat([x, y, z, w]).as_matrix()
    expected = np.concatenate([_local(first)[:116] @ turn.T + [1e5, 2e5, 30.0],
                               _local(second) + [-5.0, 0.0, 1.0]])
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-9)
    assert set(attributes) == {"red", "green", "blue", "scan", "_scan_origins"}
    assert attributes["red"].dtype == np.uint8
    np.testing.assert_array_equal(attributes["green"], np.concatenate(
        [first["colorGreen"][:116], second["colorGreen"]]))
    np.testing.assert_array_equal(np.bincount(attributes["scan"]), [116, 80])
    np.testing.assert_array_equal(attributes["_scan_origins"], [[1e5, 2e5, 30], [-5, 0, 1]])


def test_spherical_scan(tmp_path):
    gen = np.random.default_rng(3)
    rae = np.column_stack([gen.uniform(1, 40, 300), gen.uniform(-np.pi, np.pi, 300),
                           gen.uniform(-1.2, 1.2, 300)])
    _spherical_file(tmp_path / "sph.e57", rae, (10.0, -4.0, 2.0))
    points, attributes = hsurf.read(tmp_path / "sph.e57")
    r, azimuth, elevation = rae[np.arange(300) % 10 != 9].T  # every tenth point is invalid
    expected = np.column_stack([r * np.cos(elevation) * np.cos(azimuth),
                                r * np.cos(elevation) * np.sin(azimuth),
                                r * np.sin(elevation)]) + [10.0, -4.0, 2.0]
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(attributes["_viewpoint"], [10, -4, 2])
    assert np.allclose(np.linalg.norm(points - [10, -4, 2], axis=1), r)


def test_scaled_integer_coordinates_without_a_pose(tmp_path):
    """As many scanners write them: coordinates as scaled integers (0.1 mm steps), integer
    intensity and grid indices, no pose (the file's frame is the scanner's)."""
    gen = np.random.default_rng(9)
    n = 250
    counts = gen.integers(-200_000, 200_000, (n, 3))  # x 0.1 mm: +-20 m
    intensity = gen.integers(0, 2048, n)
    row, column = np.divmod(np.arange(n), 25)
    image = _new_file(tmp_path / "scaled.e57")
    prototype = {name: libe57.ScaledIntegerNode(image, 0, -200_000, 200_000, 1e-4, 0.0)
                 for name in ("cartesianX", "cartesianY", "cartesianZ")}
    prototype["intensity"] = libe57.IntegerNode(image, 0, 0, 2047)
    prototype["rowIndex"] = libe57.IntegerNode(image, 0, 0, 9)
    prototype["columnIndex"] = libe57.IntegerNode(image, 0, 0, 24)
    columns = {"cartesianX": counts[:, 0] * 1e-4, "cartesianY": counts[:, 1] * 1e-4,
               "cartesianZ": counts[:, 2] * 1e-4, "intensity": intensity.astype(np.int16),
               "rowIndex": row.astype(np.int16), "columnIndex": column.astype(np.int16)}
    _add_scan(image, prototype, columns)
    image.close()
    got, attributes = hsurf.read(tmp_path / "scaled.e57")
    np.testing.assert_allclose(got, counts * 1e-4, rtol=0, atol=1e-12)
    assert attributes["intensity"].dtype == np.uint16  # 0..2047 declared
    np.testing.assert_array_equal(attributes["intensity"], intensity)
    assert attributes["rowIndex"].dtype == np.uint8
    np.testing.assert_array_equal(attributes["rowIndex"], row)
    np.testing.assert_array_equal(attributes["columnIndex"], column)
    assert "_viewpoint" not in attributes  # no pose: where the scanner stood is not known
    hsurf.write(tmp_path / "back.e57", got, None, attributes)  # integer fields written back
    _, again = hsurf.read(tmp_path / "back.e57")
    for name in ("intensity", "rowIndex", "columnIndex"):
        np.testing.assert_array_equal(again[name], attributes[name], err_msg=name)


def test_normals_turn_with_the_scan_pose(tmp_path):
    """nor: normals are directions in the scan's frame: the pose's rotation turns them (and
    its translation does not move them), as it turns the points."""
    image = _new_file(tmp_path / "turned.e57")
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    columns = {"cartesianX": grid[:, 0], "cartesianY": grid[:, 1],
               "cartesianZ": np.zeros(100),  # the plane z = 0 of the scan, normals +z
               "nor:normalX": np.zeros(100, np.float32), "nor:normalY": np.zeros(100, np.float32),
               "nor:normalZ": np.ones(100, np.float32)}
    image.extensionsAdd("nor", "http://www.libe57.org/E57_NOR_surface_normals.txt")
    prototype = {name: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_DOUBLE)
                 for name in ("cartesianX", "cartesianY", "cartesianZ")}
    prototype.update({name: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_SINGLE)
                      for name in ("nor:normalX", "nor:normalY", "nor:normalZ")})
    quarter = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # 90 degrees about x
    _add_scan(image, prototype, columns, translation=(5.0, 6.0, 7.0), rotation=quarter)
    image.close()
    points, attributes = hsurf.read(tmp_path / "turned.e57")
    np.testing.assert_allclose(points[:, 1], 6.0, atol=1e-12)  # the plane is now y = 6
    np.testing.assert_allclose(attributes["normals"], np.tile([0, -1, 0], (100, 1)), atol=1e-6)


def test_colour_depths_follow_the_limits_and_agree_across_scans(tmp_path):
    """Colours come as 8 or 16 bits by what means full intensity (colorLimits, else the
    field's declared range); another range is stretched over 16 bits; scans of both depths
    merge as 16 bits."""
    image = _new_file(tmp_path / "depths.e57")
    names = ("colorRed", "colorGreen", "colorBlue")
    for top, limits, value in ((255, None, 255), (65535, None, 65535), (65535, (0, 255), 128),
                               (1023, None, 1023)):
        prototype = {axis: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_DOUBLE)
                     for axis in ("cartesianX", "cartesianY", "cartesianZ")}
        prototype.update({name: libe57.IntegerNode(image, 0, 0, top) for name in names})
        columns = {axis: np.arange(4.0) for axis in ("cartesianX", "cartesianY", "cartesianZ")}
        columns.update({name: np.full(4, value, np.longlong) for name in names})
        _add_scan(image, prototype, columns, colour_limits=limits)
    image.close()
    _, attributes = hsurf.read(tmp_path / "depths.e57")
    assert attributes["red"].dtype == np.uint16
    # white at 8 bits, white at 16 bits, 128 of 255, white at 10 bits
    np.testing.assert_array_equal(attributes["blue"], np.repeat([65535, 65535, 128 * 257,
                                                                 65535], 4))
    image = _new_file(tmp_path / "eight.e57")
    prototype = {axis: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_DOUBLE)
                 for axis in ("cartesianX", "cartesianY", "cartesianZ")}
    prototype.update({name: libe57.IntegerNode(image, 0, 0, 65535) for name in names})
    columns = {axis: np.arange(3.0) for axis in ("cartesianX", "cartesianY", "cartesianZ")}
    columns.update({name: np.array([0, 200, 300], np.longlong) for name in names})
    _add_scan(image, prototype, columns, colour_limits=(0, 255))
    image.close()
    _, eight = hsurf.read(tmp_path / "eight.e57")
    assert eight["green"].dtype == np.uint8
    np.testing.assert_array_equal(eight["green"], [0, 200, 255])  # beyond the limit: saturated


def _intensity_file(path, scans) -> None:
    """Scans of 4 points each: (prototype node maker, values, intensityLimits or None)."""
    image = _new_file(path)
    for node, values, limits in scans:
        prototype = {axis: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_DOUBLE)
                     for axis in ("cartesianX", "cartesianY", "cartesianZ")}
        prototype["intensity"] = node(image)
        columns = {axis: np.arange(4.0) + k for k, axis in
                   enumerate(("cartesianX", "cartesianY", "cartesianZ"))}
        columns["intensity"] = values
        _add_scan(image, prototype, columns, intensity_limits=limits)
    image.close()


def test_intensity_follows_its_limits_into_las_and_e57(tmp_path):
    """Intensity keeps its values and its limits (intensityLimits, else an integer field's
    declared range); scans of different limits are put on 0..1 before they merge. LAS
    output normalises it over the limits to 16 bits, as LAS stores intensity; E57 output
    states the limits again; a LAS intensity through E57 comes back unchanged."""
    laspy = pytest.importorskip("laspy")

    def single(image):
        return libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_SINGLE, 0.0, 2.0)

    def eleven_bits(image):
        return libe57.IntegerNode(image, 0, 0, 2047)

    unit = np.array([0.0, 0.5, 1.0, 0.25], np.float32)
    counts = np.array([0, 2047, 1024, 512], np.longlong)
    _intensity_file(tmp_path / "mixed.e57", [(single, unit * 2, (0.0, 2.0)),
                                             (eleven_bits, counts, None)])
    points, attributes = hsurf.read(tmp_path / "mixed.e57")
    np.testing.assert_array_equal(attributes["_intensity_limits"], [0.0, 1.0])
    expected = np.concatenate([unit, counts / 2047])
    np.testing.assert_allclose(attributes["intensity"], expected, rtol=1e-6)
    hsurf.write(tmp_path / "mixed.las", points, attributes=attributes)
    las = laspy.read(tmp_path / "mixed.las")
    assert "intensity_extra" not in las.point_format.dimension_names
    np.testing.assert_array_equal(las.intensity, np.round(expected * 65535).astype(np.uint16))
    hsurf.write(tmp_path / "again.e57", points, attributes=attributes)
    _, again = hsurf.read(tmp_path / "again.e57")
    np.testing.assert_array_equal(again["_intensity_limits"], [0.0, 1.0])
    np.testing.assert_allclose(again["intensity"], expected, rtol=1e-6)

    # One 11-bit scan: its own values, limits from the declared range; LAS x 65535 / 2047.
    _intensity_file(tmp_path / "eleven.e57", [(eleven_bits, counts, None)])
    points, eleven = hsurf.read(tmp_path / "eleven.e57")
    np.testing.assert_array_equal(eleven["intensity"], counts)
    np.testing.assert_array_equal(eleven["_intensity_limits"], [0, 2047])
    hsurf.write(tmp_path / "eleven.las", points, attributes=eleven)
    np.testing.assert_array_equal(laspy.read(tmp_path / "eleven.las").intensity,
                                  np.round(counts * (65535 / 2047)).astype(np.uint16))

    # Limits unknown in one scan: merged as stored, no limits, LAS keeps the floats aside.
    _intensity_file(tmp_path / "unknown.e57", [(single, unit * 2, (0.0, 2.0)),
                                               (single, unit, None)])
    points, unknown = hsurf.read(tmp_path / "unknown.e57")
    assert "_intensity_limits" not in unknown
    np.testing.assert_array_equal(unknown["intensity"], np.concatenate([unit * 2, unit]))
    hsurf.write(tmp_path / "unknown.las", points, attributes=unknown)
    las = laspy.read(tmp_path / "unknown.las")
    np.testing.assert_array_equal(las["intensity_extra"], np.concatenate([unit * 2, unit]))

    # A LAS file's 16-bit intensity: 0..65535 stated in E57, and back to LAS unchanged.
    source = laspy.read(shared_data("las", "simple.las"))
    xyz = np.column_stack([source.x, source.y, source.z])
    hsurf.write(tmp_path / "simple.e57", xyz, attributes={"intensity": source.intensity})
    xyz_back, from_las = hsurf.read(tmp_path / "simple.e57")
    np.testing.assert_array_equal(from_las["_intensity_limits"], [0, 65535])
    hsurf.write(tmp_path / "simple.las", xyz_back, attributes=from_las)
    np.testing.assert_array_equal(laspy.read(tmp_path / "simple.las").intensity,
                                  source.intensity)
    with pytest.raises(InputError, match="_intensity_limits.*none < full"):
        hsurf.write(tmp_path / "bad.las", xyz, attributes={"intensity": source.intensity,
                                                            "_intensity_limits": [5, 5]})


def test_full_disk_is_a_one_line_error_and_leaves_nothing(tmp_path, pca_model_bytes):
    """A file size limit stands in for a full disk; libE57 meets it in a write or at close."""
    import resource
    import subprocess

    pts, _ = noisy_sphere(3000)
    hsurf.write(tmp_path / "in.xyz", pts)
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    out = tmp_path / "out"
    out.mkdir()
    hsurf.write(out / "probe.e57", pts, pts.astype(np.float32))
    size = (out / "probe.e57").stat().st_size
    (out / "probe.e57").unlink()

    for cut in (size // 2, size - 300):
        def limit(cut=cut):
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (cut, resource.RLIM_INFINITY))

        done = subprocess.run(
            [sys.executable, "-m", "hsurf", "normals", str(tmp_path / "in.xyz"), "-o",
             str(out / "n.e57"), "--model", str(tmp_path / "m.onnx"), "--quiet"],
            capture_output=True, text=True, preexec_fn=limit, timeout=300)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2, done.stderr
        assert len(lines) == 1 and lines[0].startswith("hsurf: error: "), done.stderr
        assert "n.e57: writing failed" in lines[0], lines[0]
        assert not list(out.iterdir()), cut


def test_integers_beyond_64_bits_are_refused(tmp_path):
    big = np.array([2**63 + 5, 1, 2], np.uint64)
    with pytest.raises(InputError, match="'rowIndex': values up to 9223372036854775813"):
        hsurf.write(tmp_path / "big.e57", np.zeros((3, 3)), None, {"rowIndex": big})
    assert not list(tmp_path.iterdir())


def test_round_trip_of_normals_and_fields(tmp_path):
    """hsurf's own E57: 64-bit coordinates (survey offsets exact), float32 normals in the
    normals extension (a NaN row kept), intensity and colours; pye57 reads it too."""
    gen = np.random.default_rng(5)
    points = gen.normal(size=(400, 3)) * 50 + [512345.25, 4.1e6, 88.0]
    normals = gen.normal(size=(400, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[9] = np.nan
    attributes = {"intensity": gen.random(400).astype(np.float32),
                  "red": gen.integers(10, 200, 400).astype(np.uint8),  # limits 0..255 still
                  "green": gen.integers(0, 256, 400).astype(np.uint8),
                  "blue": gen.integers(0, 256, 400).astype(np.uint8),
                  "classification": np.ones(400, np.uint8)}  # no standard E57 field: dropped
    hsurf.write(tmp_path / "w.e57", points, normals, attributes)
    back, got = hsurf.read(tmp_path / "w.e57")
    np.testing.assert_array_equal(back, points)
    np.testing.assert_array_equal(got["normals"], normals)
    # No sensor given; float intensity within 0..1 is stated as limited to 0..1.
    assert set(got) == {"normals", "intensity", "red", "green", "blue", "_intensity_limits"}
    np.testing.assert_array_equal(got["_intensity_limits"], [0.0, 1.0])
    for name in ("intensity", "red", "green", "blue"):
        assert got[name].dtype == attributes[name].dtype, name
        np.testing.assert_array_equal(got[name], attributes[name], err_msg=name)
    reader = pye57.E57(str(tmp_path / "w.e57"))
    header = reader.get_header(0)
    assert header.point_fields[-3:] == ["nor:normalX", "nor:normalY", "nor:normalZ"]
    limits = header["colorLimits"]  # 8-bit colours: full intensity at 255, whatever the data
    assert [limits[f"colorRed{end}"].value() for end in ("Minimum", "Maximum")] == [0, 255]
    raw = reader.read_scan(0, intensity=True, colors=True, ignore_missing_fields=True)
    reader.close()
    np.testing.assert_array_equal(raw["cartesianX"], points[:, 0])
    np.testing.assert_array_equal(raw["colorBlue"], attributes["blue"])


def test_16_bit_colours_keep_their_range(tmp_path):
    points = np.random.default_rng(2).normal(size=(30, 3))
    colours = {name: np.arange(30, dtype=np.uint16) * 1000 + 7 for name in ("red", "green",
                                                                           "blue")}
    hsurf.write(tmp_path / "c.e57", points, None, colours)
    _, got = hsurf.read(tmp_path / "c.e57")
    for name, values in colours.items():
        assert got[name].dtype == np.uint16
        np.testing.assert_array_equal(got[name], values)
    reader = pye57.E57(str(tmp_path / "c.e57"))
    assert reader.get_header(0)["colorLimits"]["colorBlueMaximum"].value() == 65535
    reader.close()
    # Integer colours of another type and float colours: limits that mean full intensity
    for given, top in (({"red": np.array([11, 200, 90])}, 255),
                       ({"red": np.array([0.1, 0.5, 0.25])}, 1.0),
                       ({"red": np.array([3.0, 200.0, 90.0])}, 255.0)):
        channels = {name: given["red"] for name in ("red", "green", "blue")}
        hsurf.write(tmp_path / "o.e57", points[:3], None, channels)
        reader = pye57.E57(str(tmp_path / "o.e57"))
        limits = reader.get_header(0)["colorLimits"]
        assert (limits["colorRedMinimum"].value(), limits["colorRedMaximum"].value()) == (0, top)
        reader.close()
        np.testing.assert_array_equal(hsurf.read(tmp_path / "o.e57")[1]["red"], given["red"])


def test_several_scans_round_trip_with_their_sensors(tmp_path):
    first, second = _fields(60, seed=6), _fields(90, seed=7)
    writer = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    writer.write_scan_raw(first, translation=np.array([3.0, 4.0, 5.0]))
    writer.write_scan_raw(second, translation=np.array([-1.0, 0.5, 2.0]))
    writer.close()
    points, attributes = hsurf.read(tmp_path / "two.e57")
    hsurf.write(tmp_path / "again.e57", points, None, attributes)
    back, again = hsurf.read(tmp_path / "again.e57")
    np.testing.assert_allclose(back, points, rtol=0, atol=1e-12)  # local = file - origin
    np.testing.assert_array_equal(again["scan"], attributes["scan"])
    np.testing.assert_array_equal(again["_scan_origins"], attributes["_scan_origins"])
    # Points of one scan need not be contiguous: each is written with its own scanner.
    order = np.random.default_rng(0).permutation(len(points))
    shuffled = {name: value[order] for name, value in attributes.items() if name[0] != "_"}
    shuffled["_scan_origins"] = attributes["_scan_origins"]
    hsurf.write(tmp_path / "mixed.e57", points[order], None, shuffled)
    mixed, mixed_attributes = hsurf.read(tmp_path / "mixed.e57")
    grouped = order[np.argsort(attributes["scan"][order], kind="stable")]  # scan by scan
    np.testing.assert_allclose(mixed, points[grouped], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mixed_attributes["red"], attributes["red"][grouped])
    np.testing.assert_array_equal(mixed_attributes["scan"], attributes["scan"][grouped])
    origins = attributes["_scan_origins"]
    bad = {
        "must index the 2 scan origins .0..1., got values 5..6":
            {"scan": attributes["scan"] + 5, "_scan_origins": origins},
        "must index .* got values -1..0": {"scan": attributes["scan"].astype(int) - 1,
                                           "_scan_origins": origins},
        r"must be \(150,\) integers, got shape \(150,\) dtype float64":
            {"scan": attributes["scan"] * 1.0, "_scan_origins": origins},
        "finite positions, got shape .2, 3. with NaN":
            {"scan": attributes["scan"], "_scan_origins": origins * np.nan},
        r"\['_scan_origins'\] needs attributes\['scan'\]": {"_scan_origins": origins},
        r"\['_viewpoint'\] must be 3 finite numbers": {"_viewpoint": (np.inf, 0, 0)},
    }
    for message, given in bad.items():
        with pytest.raises(InputError, match=message):
            hsurf.write(tmp_path / "bad.e57", points, None, given)
        assert not list(tmp_path.glob("*bad*")), message


def test_empty_cloud_and_nan_coordinates(tmp_path):
    hsurf.write(tmp_path / "empty.e57", np.zeros((0, 3)), np.zeros((0, 3)))
    points, attributes = hsurf.read(tmp_path / "empty.e57")
    assert points.shape == (0, 3) and attributes["normals"].shape == (0, 3)
    with pytest.raises(InputError, match="E57 cannot store NaN"):
        hsurf.write(tmp_path / "nan.e57", np.full((3, 3), np.nan))
    assert not list(tmp_path.glob("nan*")) and not list(tmp_path.glob(".nan*"))


def test_cli_orients_each_point_towards_its_own_scanner(tmp_path, pca_model_bytes, capsys):
    """Two scanners on either side of a sphere: by default every normal faces the scanner
    that measured its point, so all face outward."""
    pts, truth = noisy_sphere(6000, seed=8)
    seen = np.abs(pts[:, 0]) > 0.3
    pts, truth = pts[seen], truth[seen]
    east = pts[:, 0] > 0
    writer = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    for side, origin in ((east, [6.0, 0, 0]), (~east, [-6.0, 0, 0])):
        local = pts[side] - origin
        writer.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1],
                               "cartesianZ": local[:, 2]}, translation=np.array(origin))
    writer.close()
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    assert cli.main(["normals", str(tmp_path / "two.e57"), "-o", str(tmp_path / "out.ply"),
                     "--model", str(tmp_path / "m.onnx"), "--quiet"]) == 0
    points, attributes = hsurf.read(tmp_path / "out.ply")
    order = np.concatenate([np.flatnonzero(east), np.flatnonzero(~east)])
    np.testing.assert_allclose(points, pts[order], atol=1e-5)  # float32 in pye57's file
    facing = np.einsum("ij,ij->i", attributes["normals"], truth[order])
    assert np.all(facing > 0.5)  # outward, both sides
    assert np.array_equal(attributes["scan"], np.repeat([0, 1], [east.sum(), (~east).sum()]))


def test_cli_without_poses_or_with_nan_points(tmp_path, pca_model_bytes, capsys):
    """A file whose scans have no pose places no scanner: no orientation by default, and
    --orient viewpoint asks for --viewpoint. NaN coordinates cannot go to E57: refused
    before any work, naming the input."""
    (tmp_path / "m.onnx").write_bytes(pca_model_bytes(16))
    pts, _ = noisy_sphere(300)
    image = _new_file(tmp_path / "bare.e57")
    axes = ("cartesianX", "cartesianY", "cartesianZ")
    _add_scan(image, {a: libe57.FloatNode(image, 0.0, libe57.FloatPrecision.E57_DOUBLE)
                      for a in axes}, {a: pts[:, i] for i, a in enumerate(axes)})
    image.close()
    common = ["--model", str(tmp_path / "m.onnx"), "--quiet"]
    assert cli.main(["normals", str(tmp_path / "bare.e57"), "-o", str(tmp_path / "o.ply"),
                     *common]) == 0
    assert cli.main(["normals", str(tmp_path / "bare.e57"), "-o", str(tmp_path / "v.ply"),
                     "--orient", "viewpoint", *common]) == 2
    assert "states no sensor position" in capsys.readouterr().err
    pts[5] = np.nan
    hsurf.write(tmp_path / "nan.xyz", pts)
    assert cli.main(["normals", str(tmp_path / "nan.xyz"), "-o", str(tmp_path / "n.e57"),
                     *common]) == 2
    err = capsys.readouterr().err
    assert "nan.xyz: 1 points have NaN or infinite coordinates, which .e57 cannot" in err
    assert not (tmp_path / "n.e57").exists()


def test_damaged_files_name_themselves(tmp_path):
    points, normals = noisy_sphere(300)
    hsurf.write(tmp_path / "good.e57", points, normals)
    raw = (tmp_path / "good.e57").read_bytes()
    cases = {"cut.e57": raw[: len(raw) // 2], "head.e57": raw[:100],
             "garbage.e57": bytes(range(256)) * 20}
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF
    cases["flipped.e57"] = bytes(flipped)
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PointCloudFileError) as caught:
            hsurf.read(tmp_path / name)
        message = str(caught.value)
        assert message.startswith(f"{tmp_path / name}: ") and "\n" not in message, message
    images_only = tmp_path / "images.e57"
    _new_file(images_only, scans=False).close()
    with pytest.raises(PointCloudFileError, match="holds no 3D scans"):
        hsurf.read(images_only)


def test_without_pye57_e57_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    hsurf.write(tmp_path / "a.e57", *noisy_sphere(50))
    monkeypatch.setitem(sys.modules, "pye57", None)
    for call in (lambda: hsurf.read(tmp_path / "a.e57"),
                 lambda: hsurf.write(tmp_path / "b.e57", np.zeros((3, 3))),
                 lambda: hsurf.io.check_output(tmp_path / "b.e57")):
        with pytest.raises(MissingDependencyError, match=r"pip install 'hsurf\[e57\]'"):
            call()
    assert not (tmp_path / "b.e57").exists()
    hsurf.write(tmp_path / "a.xyz", *noisy_sphere(50))
    assert cli.main(["normals", str(tmp_path / "a.xyz"), "-o", str(tmp_path / "b.e57")]) == 2
    assert "hsurf[e57]" in capsys.readouterr().err
