"""Tests of hsurf.training.data: PCPNet files, synthetic shapes, mesh sampling, corruption."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hsurf.training.data import corruption, mesh_sampling, pcpnet, shapes
from hsurf.training.data.surface_sample import SurfaceSample, bounding_box_diagonal

from reference import angle_deg

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
PCPNET_FOLDER = SHARED_DATA / "pcpnet_format"
BUNNY_MESH = SHARED_DATA / "meshes" / "stanford-bunny.obj"


def require_shared(path: Path) -> Path:
    if not path.exists():
        pytest.skip("../shared/data not present")
    return path


def unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------
# Synthetic shapes: common contract


@pytest.mark.parametrize("kind", sorted(shapes.SHAPE_KINDS))
def test_random_shape_contract_and_reproducibility(kind: str) -> None:
    first = shapes.random_shape(np.random.default_rng(7), 3000, kinds=[kind])
    again = shapes.random_shape(np.random.default_rng(7), 3000, kinds=[kind])
    other = shapes.random_shape(np.random.default_rng(8), 3000, kinds=[kind])

    assert first.kind == kind
    assert first.points.shape == (3000, 3) and first.points.dtype == np.float64
    assert first.normals.shape == (3000, 3) and first.normals.dtype == np.float32
    assert np.isfinite(first.points).all() and np.isfinite(first.normals).all()
    np.testing.assert_allclose(np.linalg.norm(first.normals, axis=1), 1.0, atol=1e-6)
    assert bounding_box_diagonal(first.points) == pytest.approx(1.0)
    np.testing.assert_allclose(first.points.max(0) + first.points.min(0), 0.0, atol=1e-12)
    np.testing.assert_array_equal(first.points, again.points)
    np.testing.assert_array_equal(first.normals, again.normals)
    assert not np.array_equal(first.points, other.points)


def test_random_shape_draws_many_kinds_and_honours_size() -> None:
    rng = np.random.default_rng(0)
    kinds = {shapes.random_shape(rng, 500, bbox_diagonal=2.0).kind for _ in range(60)}
    assert len(kinds) >= 9
    sample = shapes.random_shape(rng, 20_000, kinds=["torus"], bbox_diagonal=3.0)
    assert len(sample) == 20_000
    assert bounding_box_diagonal(sample.points) == pytest.approx(3.0)
    diagonals = [
        bounding_box_diagonal(shapes.random_shape(rng, 100, bbox_diagonal=(0.5, 2.0)).points)
        for _ in range(20)
    ]
    assert 0.5 <= min(diagonals) < max(diagonals) <= 2.0
    with pytest.raises(ValueError, match="unknown shape kinds"):
        shapes.random_shape(rng, 10, kinds=["teapot"])


def test_random_rotation_is_proper_orthonormal() -> None:
    rotation = shapes.random_rotation(np.random.default_rng(3))
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)


# ---------------------------------------------------------------------------
# Synthetic shapes: geometry


def test_sphere_normals_are_position_directions() -> None:
    sample = shapes.sphere(0.7).sample(np.random.default_rng(1), 20_000)
    np.testing.assert_allclose(np.linalg.norm(sample.points, axis=1), 0.7, atol=1e-12)
    assert angle_deg(sample.normals, unit(sample.points), oriented=True).max() < 1e-3
    # Archimedes: equal-height zones of a sphere have equal area.
    band = np.abs(sample.points[:, 2]) < 0.35
    assert band.mean() == pytest.approx(0.5, abs=0.015)


def test_box_normals_axis_aligned_and_points_on_faces() -> None:
    half = np.array([0.5, 0.2, 0.8])
    sample = shapes.box(half).sample(np.random.default_rng(2), 20_000)
    normals = sample.normals.astype(np.float64)
    axis = np.argmax(np.abs(normals), axis=1)
    np.testing.assert_array_equal(np.abs(normals[np.arange(len(axis)), axis]), 1.0)
    assert np.count_nonzero(normals, axis=1).max() == 1
    # Each point lies on the face its normal names, and inside the other two slabs.
    on_face = sample.points[np.arange(len(axis)), axis] * normals[np.arange(len(axis)), axis]
    np.testing.assert_allclose(on_face, half[axis], atol=1e-12)
    assert (np.abs(sample.points) <= half + 1e-12).all()
    # Area weighting: the share of points on each face pair matches its area share.
    face_areas = 8.0 * np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    shares = np.bincount(axis, minlength=3) / len(axis)
    np.testing.assert_allclose(shares, face_areas / face_areas.sum(), atol=0.015)


def test_wedge_and_polyhedron_faces_are_planes_of_the_solid() -> None:
    rng = np.random.default_rng(4)
    for solid in (
        shapes.wedge(1.0, 0.6, 0.8, apex_shift=0.2),
        shapes.random_convex_polyhedron(rng),
    ):
        sample = solid.sample(rng, 10_000)
        distances = sample.points @ solid.plane_normals.T - solid.plane_offsets
        assert distances.max() < 1e-12
        # The normal is that of a plane the point lies on.
        nearest_plane = np.argmax(distances, axis=1)
        np.testing.assert_allclose(np.abs(distances).min(axis=1), 0.0, atol=1e-12)
        np.testing.assert_allclose(sample.normals, solid.plane_normals[nearest_plane], atol=1e-6)
    wedge = shapes.wedge(1.0, 0.6, 0.8)
    assert wedge.area() == pytest.approx(
        1.0 * 0.6 + 2 * 0.8 * math.hypot(0.5, 0.6) + 0.8, rel=1e-12
    )


def test_height_field_normals_match_finite_differences() -> None:
    rng = np.random.default_rng(5)
    field = shapes.SHAPE_KINDS["height_field"](rng)
    sample = field.sample(rng, 5000)
    xy = sample.points[:, :2]
    np.testing.assert_allclose(sample.points[:, 2], field.height(xy), atol=1e-12)
    step = 1e-6
    dx = (field.height(xy + [step, 0.0]) - field.height(xy - [step, 0.0])) / (2 * step)
    dy = (field.height(xy + [0.0, step]) - field.height(xy - [0.0, step])) / (2 * step)
    reference = unit(np.column_stack([-dx, -dy, np.ones(len(xy))]))
    assert angle_deg(sample.normals, reference, oriented=True).max() < 1e-3
    assert (np.abs(xy) <= np.asarray(field.half_size) + 1e-12).all()


def _finite_difference_star_normals(solid, directions: np.ndarray) -> np.ndarray:
    """Normals of a star-shaped surface from central differences of its radial map."""
    tangent_a = unit(np.cross(directions, [0.3, 0.5, 0.8]))
    tangent_b = np.cross(directions, tangent_a)
    step = 1e-6

    def surface(d: np.ndarray) -> np.ndarray:
        d = unit(d)
        return solid.surface_radius(d)[:, None] * d

    du = surface(directions + step * tangent_a) - surface(directions - step * tangent_a)
    dv = surface(directions + step * tangent_b) - surface(directions - step * tangent_b)
    normals = unit(np.cross(du, dv))
    return normals * np.sign(np.einsum("ij,ij->i", normals, directions))[:, None]


@pytest.mark.parametrize("kind", ["deformed_sphere", "superquadric"])
def test_star_shaped_normals_match_geometry(kind: str) -> None:
    rng = np.random.default_rng(6)
    solid = shapes.SHAPE_KINDS[kind](rng)
    sample = solid.sample(rng, 5000)
    assert np.abs(solid.signed_value(sample.points)).max() < 1e-12
    reference = _finite_difference_star_normals(solid, unit(sample.points))
    assert angle_deg(sample.normals, reference, oriented=True).max() < 1e-3


def test_star_shaped_sampling_is_uniform_by_area() -> None:
    """Compare region shares with exact area-weighted sampling of a fine mesh of the surface."""
    rng = np.random.default_rng(9)
    solid = shapes.Superquadric((1.0, 0.5, 0.3), exponent_z=0.4, exponent_xy=0.6)
    polar = np.linspace(0.0, math.pi, 121)
    azimuth = np.linspace(0.0, 2.0 * math.pi, 240, endpoint=False)
    p, a = np.meshgrid(polar, azimuth, indexing="ij")
    directions = np.stack([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)], -1)
    vertices = (solid.surface_radius(directions.reshape(-1, 3))[:, None]) * directions.reshape(
        -1, 3
    )
    grid = np.arange(vertices.shape[0]).reshape(p.shape)
    right = np.roll(grid, -1, axis=1)
    faces = np.concatenate(
        [
            np.stack([grid[:-1], grid[1:], right[1:]], -1).reshape(-1, 3),
            np.stack([grid[:-1], right[1:], right[:-1]], -1).reshape(-1, 3),
        ]
    )
    reference, _ = mesh_sampling.sample_triangles(rng, vertices, faces, 200_000)
    sample = solid.sample(rng, 200_000)

    def region(points: np.ndarray) -> np.ndarray:
        d = unit(points)
        octant = (d[:, 0] > 0) * 1 + (d[:, 1] > 0) * 2 + (d[:, 2] > 0) * 4
        return octant * 3 + np.digitize(np.abs(d[:, 2]), [0.4, 0.8])

    expected = np.bincount(region(reference.points), minlength=24) / 200_000
    measured = np.bincount(region(sample.points), minlength=24) / 200_000
    naive = np.bincount(region(shapes._random_directions(rng, 200_000)), minlength=24) / 200_000
    assert np.abs(measured - expected).max() < 0.004
    assert np.abs(naive - expected).max() > 0.02  # the check is sensitive to non-uniformity


def test_torus_cylinder_cone_on_surface_outward_and_area_weighted() -> None:
    rng = np.random.default_rng(10)
    for solid in (shapes.Torus(1.0, 0.4), shapes.Cylinder(0.5, 1.2), shapes.Cone(0.6, 1.0)):
        sample = solid.sample(rng, 40_000)
        assert np.abs(solid.signed_value(sample.points)).max() < 1e-12
        outside = solid.signed_value(sample.points + 1e-6 * sample.normals)
        inside = solid.signed_value(sample.points - 1e-6 * sample.normals)
        assert (outside > 0).all() and (inside < 0).all()
    torus = shapes.Torus(1.0, 0.4).sample(rng, 40_000)
    outer_share = (np.hypot(torus.points[:, 0], torus.points[:, 1]) > 1.0).mean()
    assert outer_share == pytest.approx(0.5 + 0.4 / (math.pi * 1.0), abs=0.01)
    np.testing.assert_allclose(
        angle_deg(
            torus.normals,
            unit(torus.points - np.column_stack([unit(torus.points[:, :2]), np.zeros(len(torus))])),
            oriented=True,
        ),
        0.0,
        atol=1e-3,
    )
    cylinder = shapes.Cylinder(0.5, 1.2)
    on_caps = (np.abs(cylinder.sample(rng, 40_000).normals[:, 2]) > 0.5).mean()
    assert on_caps == pytest.approx(2 * math.pi * 0.25 / cylinder.area(), abs=0.01)


def test_csg_union_keeps_only_the_outer_boundary() -> None:
    rng = np.random.default_rng(11)
    parts = (
        shapes.box((0.5, 0.5, 0.5)),
        shapes.Transformed(shapes.sphere(0.45), np.eye(3), np.array([0.5, 0.0, 0.0])),
        shapes.Transformed(
            shapes.Cylinder(0.2, 1.6), shapes.random_rotation(rng), np.array([0.0, 0.3, 0.0])
        ),
    )
    union = shapes.CsgUnion(parts)
    sample = union.sample(rng, 30_000)
    assert len(sample) == 30_000
    for part in parts:
        assert not part.contains(sample.points, margin=1e-9).any()
    distance_to_parts = np.min([np.abs(part.signed_value(sample.points)) for part in parts], axis=0)
    assert distance_to_parts.max() < 1e-12
    # Each normal points out of the union.
    assert (union.signed_value(sample.points + 1e-4 * sample.normals) > 0).all()
    # Part of the box and of the sphere is hidden, so both contribute less than their area.
    on_sphere = np.abs(parts[1].signed_value(sample.points)) < 1e-12
    sphere_area = 4 * math.pi * 0.45**2
    total_area = sum(part.area() for part in parts)
    assert on_sphere.mean() < 0.9 * sphere_area / total_area


def test_random_union_has_no_point_inside_a_part() -> None:
    rng = np.random.default_rng(12)
    for _ in range(3):
        union = shapes.SHAPE_KINDS["csg_union"](rng)
        sample = union.sample(rng, 10_000)
        assert not union.contains(sample.points, margin=1e-9).any()


def test_thin_sheet_two_parallel_sides() -> None:
    rng = np.random.default_rng(13)
    sheet = shapes.SHAPE_KINDS["thin_sheet"](rng)
    sample = sheet.sample(rng, 10_000)
    upward = sample.normals[:, 2] > 0
    assert 0.45 < upward.mean() < 0.55
    # Each side lies half the thickness from the base surface, along its own normal.
    base = sample.points - (0.5 * sheet.thickness) * sample.normals
    side = np.where(upward, 1.0, -1.0)[:, None]
    np.testing.assert_allclose(base[:, 2], sheet.base.height(base[:, :2]), atol=1e-6)
    _, base_normals = sheet.base.surface_at(base[:, :2])
    assert angle_deg(side * sample.normals, base_normals, oriented=True).max() < 1e-2

    plate = shapes.SHAPE_KINDS["thin_plate"](rng)
    plate_sample = plate.sample(rng, 10_000)
    thickness = 2 * plate.plane_offsets[2]
    assert thickness < 0.1
    big_faces = np.abs(plate_sample.normals[:, 2]) == 1.0
    assert big_faces.mean() > 0.9
    np.testing.assert_allclose(np.abs(plate_sample.points[big_faces, 2]), thickness / 2, atol=1e-12)


# ---------------------------------------------------------------------------
# Corruption


@pytest.mark.parametrize("fraction", [0.0012, 0.006, 0.012])
def test_gaussian_noise_sigma_matches_request(fraction: float) -> None:
    clean = shapes.box((1.0, 0.5, 0.25)).sample(np.random.default_rng(14), 50_000)
    noisy = corruption.add_gaussian_noise(np.random.default_rng(15), clean.points, fraction)
    expected_sigma = fraction * bounding_box_diagonal(clean.points)
    assert corruption.noise_sigma(clean.points, fraction) == pytest.approx(expected_sigma)
    displacement = noisy - clean.points
    assert displacement.std(axis=0) == pytest.approx(np.full(3, expected_sigma), rel=0.02)
    assert np.abs(displacement.mean(axis=0)).max() < 0.02 * expected_sigma
    assert corruption.PCPNET_NOISE_FRACTIONS["noise_white_1.00e-02"] == 0.0012


def test_gradient_density_falls_linearly_along_direction() -> None:
    rng = np.random.default_rng(16)
    points = rng.uniform(-1.0, 1.0, (100_000, 3))
    direction = np.array([1.0, 0.0, 0.0])
    probabilities = corruption.gradient_keep_probability(points, direction, 0.1, 0.9)
    kept = corruption.gradient_density_indices(rng, points, 0.1, 0.9, direction=direction)
    assert np.all(np.diff(kept) > 0)
    expected = probabilities.sum()
    assert abs(len(kept) - expected) < 5 * math.sqrt(expected)
    shares = [
        np.isin(np.flatnonzero((points[:, 0] >= lo) & (points[:, 0] < lo + 0.4)), kept).mean()
        for lo in (-1.0, -0.2, 0.6)
    ]
    assert shares == pytest.approx([0.82, 0.5, 0.18], abs=0.02)
    random_direction_kept = corruption.gradient_density_indices(rng, points)
    assert 0.4 * len(points) < len(random_direction_kept) < 0.65 * len(points)


def test_striped_density_thins_bands_only() -> None:
    rng = np.random.default_rng(17)
    points = rng.uniform(0.0, 1.0, (100_000, 3))
    direction = np.array([0.0, 0.0, 1.0])
    kept = corruption.striped_density_indices(
        rng,
        points,
        n_stripes=4,
        stripe_fraction=0.5,
        sparse_keep=0.05,
        direction=direction,
        phase=0.0,
    )
    position = (points[:, 2] - points[:, 2].min()) / np.ptp(points[:, 2])
    in_stripe = np.mod(position * 4, 1.0) < 0.5
    kept_mask = np.zeros(len(points), dtype=bool)
    kept_mask[kept] = True
    assert kept_mask[~in_stripe].all()
    assert kept_mask[in_stripe].mean() == pytest.approx(0.05, abs=0.005)
    assert len(kept) == pytest.approx(0.525 * len(points), rel=0.02)


def test_corrupt_sample_keeps_clean_normals_of_source_points() -> None:
    rng = np.random.default_rng(18)
    clean = shapes.sphere(1.0).sample(rng, 20_000)
    for density in ("uniform", "gradient", "striped"):
        noisy, source = corruption.corrupt_sample(rng, clean, noise_fraction=0.006, density=density)
        assert len(noisy) == len(source) <= len(clean)
        np.testing.assert_array_equal(noisy.normals, clean.normals[source])
        displacement = noisy.points - clean.points[source]
        sigma = 0.006 * bounding_box_diagonal(clean.points)
        assert displacement.std() == pytest.approx(sigma, rel=0.05)
    assert len(corruption.corrupt_sample(rng, clean, density="striped")[1]) < 0.8 * len(clean)
    with pytest.raises(ValueError, match="density"):
        corruption.corrupt_sample(rng, clean, density="random")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------
# PCPNet files


def write_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_pcpnet_round_trip_and_lists(tmp_path: Path) -> None:
    sample = shapes.random_shape(np.random.default_rng(19), 200)
    queries = np.array([0, 5, 199])
    pcpnet.write_shape(tmp_path, "blob", sample.points, sample.normals, queries)
    shape = pcpnet.read_shape(tmp_path, "blob")
    assert shape.name == "blob" and len(shape) == 200
    assert shape.points.dtype == np.float64 and shape.normals.dtype == np.float32
    assert shape.query_indices is not None and shape.query_indices.dtype == np.int64
    np.testing.assert_allclose(shape.points, sample.points, atol=5e-7)
    np.testing.assert_allclose(shape.normals, sample.normals, atol=5e-7)
    np.testing.assert_array_equal(shape.query_indices, queries)

    pcpnet.write_shape(tmp_path, "plain", sample.points, sample.normals)
    assert pcpnet.read_shape(tmp_path, "plain").query_indices is None

    list_file = write_text(tmp_path / "set.txt", "blob\r\n\r\nplain\n  \nghost\n")
    names = pcpnet.read_list(list_file)
    assert names == ["blob", "plain", "ghost"]
    assert pcpnet.missing_shapes(tmp_path, names) == ["ghost"]
    assert [s.name for s in pcpnet.read_shapes(tmp_path, names, skip_missing=True)] == [
        "blob",
        "plain",
    ]
    with pytest.raises(FileNotFoundError):
        pcpnet.read_shapes(tmp_path, names)


def test_pcpnet_missing_files_raise_oserror(tmp_path: Path) -> None:
    with pytest.raises(OSError, match=r"nothing\.xyz"):
        pcpnet.read_shape(tmp_path, "nothing")
    write_text(tmp_path / "half.xyz", "0 0 0\n1 1 1\n")
    with pytest.raises(FileNotFoundError, match=r"half\.normals"):
        pcpnet.read_shape(tmp_path, "half")
    with pytest.raises(FileNotFoundError):
        pcpnet.read_list(tmp_path / "no_list.txt")


@pytest.mark.parametrize(
    ("xyz", "normals", "bad_file", "line", "message"),
    [
        ("0 0 0\n1 1 1\n", "0 0 1\n", "s.normals", None, "has 1 rows but s.xyz has 2"),
        ("0 0 0\n1 1 1\nnan 0 0\n", "0 0 1\n0 0 1\n0 0 1\n", "s.xyz", 3, "non-finite"),
        ("0 0 0\n\n1 1 1\n", "0 0 1\n0 0 1\n0 inf 1\n", "s.normals", 3, "non-finite"),
        ("0 0 0\n1 1\n", "0 0 1\n0 0 1\n", "s.xyz", 2, "expected 3 values, found 2"),
        ("0 0 0\n1 x 1\n", "0 0 1\n0 0 1\n", "s.xyz", 2, "'x' is not a valid number"),
        ("0 0 0 0\n", "0 0 1\n", "s.xyz", 1, "expected 3 values, found 4"),
        ("", "", "s.xyz", None, "no rows"),
    ],
)
def test_pcpnet_malformed_content_names_file_and_line(
    tmp_path: Path, xyz: str, normals: str, bad_file: str, line: int | None, message: str
) -> None:
    write_text(tmp_path / "s.xyz", xyz)
    write_text(tmp_path / "s.normals", normals)
    with pytest.raises(pcpnet.PcpnetFormatError, match=message) as caught:
        pcpnet.read_shape(tmp_path, "s")
    assert isinstance(caught.value, ValueError)
    assert caught.value.path.name == bad_file
    assert caught.value.line == line
    location = f"{bad_file}:{line}:" if line is not None else f"{bad_file}:"
    assert location in str(caught.value)


def test_pcpnet_query_index_errors(tmp_path: Path) -> None:
    write_text(tmp_path / "s.xyz", "0 0 0\n1 1 1\n")
    write_text(tmp_path / "s.normals", "0 0 1\n0 0 1\n")
    write_text(tmp_path / "s.pidx", "0\n2\n")
    with pytest.raises(pcpnet.PcpnetFormatError, match=r"s\.pidx:2: index 2 outside \[0, 2\)"):
        pcpnet.read_shape(tmp_path, "s")
    write_text(tmp_path / "s.pidx", "0\n1.5\n")
    with pytest.raises(pcpnet.PcpnetFormatError, match=r"s\.pidx:2: '1\.5' is not a valid integer"):
        pcpnet.read_shape(tmp_path, "s")


def test_pcpnet_real_shapes() -> None:
    folder = require_shared(PCPNET_FOLDER)
    cube = pcpnet.read_shape(folder, "cube100k")
    assert cube.points.shape == (100_000, 3) and cube.normals.shape == (100_000, 3)
    np.testing.assert_allclose(np.linalg.norm(cube.normals, axis=1), 1.0, atol=1e-5)
    # Cube in [-1, 1]^3: each point lies on the face its (axis-aligned) normal names.
    axis = np.argmax(np.abs(cube.normals), axis=1)
    rows = np.arange(len(cube))
    assert (np.abs(cube.normals[rows, axis]) == 1.0).all()
    np.testing.assert_allclose(cube.points[rows, axis] * cube.normals[rows, axis], 1.0, atol=1e-6)

    bunny = pcpnet.read_shape(folder, "bunny100k")
    assert len(bunny) == 100_000 and bunny.query_indices is None
    np.testing.assert_allclose(np.linalg.norm(bunny.normals, axis=1), 1.0, atol=1e-5)

    listed = pcpnet.read_list(folder / "list" / "trainingset_no_noise.txt")
    assert "bunny100k" in listed
    missing = pcpnet.missing_shapes(folder, listed)
    assert "bunny100k" not in missing and "fandisk100k" in missing
    assert len(pcpnet.read_list(folder / "list" / "testset_all.txt")) == 108


# ---------------------------------------------------------------------------
# Mesh sampling

TETRAHEDRON_VERTICES = np.array(
    [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
)
# Wound counter-clockwise seen from outside; the last face is a degenerate sliver.
TETRAHEDRON_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [0, 1, 1]])


def assert_points_on_their_faces(
    sample: SurfaceSample, face_index: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> None:
    corners = vertices[faces[face_index]]
    edge_1, edge_2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    offset = sample.points - corners[:, 0]
    # Solve offset = u * edge_1 + v * edge_2 in the least-squares sense.
    gram = np.stack(
        [
            np.stack(
                [np.einsum("ij,ij->i", edge_1, edge_1), np.einsum("ij,ij->i", edge_1, edge_2)], -1
            ),
            np.stack(
                [np.einsum("ij,ij->i", edge_1, edge_2), np.einsum("ij,ij->i", edge_2, edge_2)], -1
            ),
        ],
        -2,
    )
    rhs = np.stack(
        [np.einsum("ij,ij->i", offset, edge_1), np.einsum("ij,ij->i", offset, edge_2)], -1
    )
    u, v = np.linalg.solve(gram, rhs[..., None])[..., 0].T
    scale = np.linalg.norm(edge_1, axis=1) + np.linalg.norm(edge_2, axis=1)
    residual = np.linalg.norm(offset - u[:, None] * edge_1 - v[:, None] * edge_2, axis=1)
    assert (residual <= 1e-9 * scale).all()
    assert (u >= -1e-9).all() and (v >= -1e-9).all() and (u + v <= 1 + 1e-9).all()
    face_normals = unit(np.cross(edge_1, edge_2))
    assert angle_deg(sample.normals, face_normals, oriented=True).max() < 1e-3


def test_tetrahedron_sampling_points_on_faces_with_face_normals() -> None:
    rng = np.random.default_rng(20)
    sample, face_index = mesh_sampling.sample_triangles(
        rng, TETRAHEDRON_VERTICES, TETRAHEDRON_FACES, 20_000
    )
    assert sample.points.dtype == np.float64 and sample.normals.dtype == np.float32
    assert not (face_index == 4).any()  # the zero-area face is never drawn
    assert_points_on_their_faces(sample, face_index, TETRAHEDRON_VERTICES, TETRAHEDRON_FACES)
    # Area weighting: the slanted face has area sqrt(3)/2, the others 1/2 each.
    shares = np.bincount(face_index, minlength=4)[:4] / len(face_index)
    areas = np.array([0.5, 0.5, 0.5, math.sqrt(3) / 2])
    np.testing.assert_allclose(shares, areas / areas.sum(), atol=0.015)
    # Outward normals: the centroid lies behind every face.
    centroid = TETRAHEDRON_VERTICES.mean(axis=0)
    assert (np.einsum("ij,ij->i", sample.normals, sample.points - centroid) > 0).all()
    with pytest.raises(ValueError, match="positive area"):
        mesh_sampling.sample_triangles(rng, TETRAHEDRON_VERTICES, np.array([[0, 1, 1]]), 10)


def test_tetrahedron_obj_file_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("trimesh")
    lines = [f"v {x} {y} {z}" for x, y, z in TETRAHEDRON_VERTICES]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in TETRAHEDRON_FACES[:4]]
    path = write_text(tmp_path / "tetrahedron.obj", "\n".join(lines) + "\n")
    mesh = mesh_sampling.load_mesh(path)
    np.testing.assert_array_equal(mesh.vertices, TETRAHEDRON_VERTICES)
    np.testing.assert_array_equal(mesh.faces, TETRAHEDRON_FACES[:4])
    assert mesh.signed_volume() == pytest.approx(1.0 / 6.0)
    sample = mesh_sampling.sample_mesh_file(np.random.default_rng(21), path, 1000)
    assert len(sample) == 1000 and sample.kind == "mesh:tetrahedron"
    with pytest.raises(FileNotFoundError):
        mesh_sampling.load_mesh(tmp_path / "absent.obj")


def test_bunny_mesh_sampling() -> None:
    require_shared(BUNNY_MESH)
    pytest.importorskip("trimesh")
    mesh = mesh_sampling.load_mesh(BUNNY_MESH)
    assert mesh.vertices.shape[0] == 34_834 and mesh.faces.shape[0] > 60_000
    assert mesh.signed_volume() > 0.0  # faces wound outwards
    sample, face_index = mesh_sampling.sample_triangles(
        np.random.default_rng(22), mesh.vertices, mesh.faces, 50_000
    )
    assert_points_on_their_faces(sample, face_index, mesh.vertices, mesh.faces)
    np.testing.assert_allclose(np.linalg.norm(sample.normals, axis=1), 1.0, atol=1e-6)
    normalized = sample.normalized(1.0)
    assert bounding_box_diagonal(normalized.points) == pytest.approx(1.0)


def test_stripes_start_at_their_phase_and_noise_scales_with_the_reference():
    from hsurf.training.data.corruption import add_gaussian_noise, striped_keep_probability

    x = np.r_[0.0, np.linspace(0.005, 0.995, 100), 1.0]  # positions along x, in [0, 1]
    line = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    east = np.array([1.0, 0.0, 0.0])
    first = striped_keep_probability(line, east, n_stripes=1, stripe_fraction=0.5, phase=0.0)
    second = striped_keep_probability(line, east, n_stripes=1, stripe_fraction=0.5, phase=0.5)
    inner = slice(0, -1)  # the far end, position 1, is the next period's start
    np.testing.assert_array_equal((first < 1.0)[inner], (x < 0.5)[inner])
    np.testing.assert_array_equal((second < 1.0)[inner], (x >= 0.5)[inner])
    # Noise is a fraction of the reference's diagonal, not of the subset being displaced.
    cube = np.random.default_rng(0).random((4000, 3)) * 10.0
    subset = cube[:200] * 0.01  # a tiny patch of it
    moved = add_gaussian_noise(np.random.default_rng(1), subset, 0.01, reference_points=cube)
    diagonal = np.linalg.norm(cube.max(axis=0) - cube.min(axis=0))
    assert np.std(moved - subset) == pytest.approx(0.01 * diagonal, rel=0.1)
