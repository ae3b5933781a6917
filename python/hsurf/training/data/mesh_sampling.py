"""Area-weighted point sampling on triangle meshes, with exact face normals.

Reading OBJ/PLY/STL files needs the optional training dependency ``trimesh``;
sampling an in-memory mesh (:func:`sample_triangles`) needs numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import require
from .surface_sample import SurfaceSample

__all__ = [
    "TriangleMesh",
    "load_mesh",
    "sample_mesh_file",
    "sample_triangles",
    "triangle_areas_and_normals",
]

# Faces whose area is below this fraction of the largest face area are treated as
# degenerate: their normal is numerically meaningless and they are never sampled.
DEFAULT_MIN_AREA_FRACTION = 1e-12


@dataclass(frozen=True)
class TriangleMesh:
    """A triangle mesh: vertices (V, 3) float64 and faces (F, 3) int64 vertex indices.

    Face normals follow the winding order (counter-clockwise seen from outside is outward).
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
            raise ValueError(f"face indices must lie in [0, {vertices.shape[0]})")
        if not np.isfinite(vertices).all():
            raise ValueError("mesh vertices contain non-finite coordinates")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    def signed_volume(self) -> float:
        """Enclosed volume; positive when faces wind outwards (meaningful for closed meshes)."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def triangle_areas_and_normals(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Areas (F,) float64 and unit normals (F, 3) float64 of the triangles ``faces`` (F, 3).

    Zero-area faces get a zero normal.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    a = vertices[faces[:, 0]]
    doubled_area_vectors = np.cross(vertices[faces[:, 1]] - a, vertices[faces[:, 2]] - a)
    doubled_areas = np.linalg.norm(doubled_area_vectors, axis=1)
    normals = np.divide(
        doubled_area_vectors,
        doubled_areas[:, None],
        out=np.zeros_like(doubled_area_vectors),
        where=doubled_areas[:, None] > 0.0,
    )
    return 0.5 * doubled_areas, normals


def sample_triangles(
    rng: np.random.Generator,
    vertices: np.ndarray,
    faces: np.ndarray,
    n_points: int,
    face_normals: np.ndarray | None = None,
    min_area_fraction: float = DEFAULT_MIN_AREA_FRACTION,
) -> tuple[SurfaceSample, np.ndarray]:
    """Sample ``n_points`` uniformly by area on triangles.

    Args:
        rng: random generator.
        vertices: (V, 3) float vertex positions.
        faces: (F, 3) int vertex indices per triangle.
        n_points: number of points to draw.
        face_normals: optional (F, 3) normals to use instead of the winding-order normals
            (e.g. exact plane normals of a polyhedron); they are normalised.
        min_area_fraction: faces with area <= this fraction of the largest face are skipped.

    Returns:
        The sample (points float64, normals float32 of the face each point lies on)
        and the (N,) int64 index of that face.

    Raises:
        ValueError: if ``n_points`` is negative or the mesh has no face with positive area.
    """
    if n_points < 0:
        raise ValueError(f"n_points must be non-negative, got {n_points}")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    areas, winding_normals = triangle_areas_and_normals(vertices, faces)
    if areas.size == 0 or areas.max() <= 0.0:
        raise ValueError("mesh has no triangle with positive area")
    weights = np.where(areas > min_area_fraction * areas.max(), areas, 0.0)
    if face_normals is None:
        normals_per_face = winding_normals
    else:
        normals_per_face = np.asarray(face_normals, dtype=np.float64)
        if normals_per_face.shape != faces.shape:
            raise ValueError(
                f"face_normals must have shape {faces.shape}, got {normals_per_face.shape}"
            )
        normals_per_face = normals_per_face / np.linalg.norm(
            normals_per_face, axis=1, keepdims=True
        )

    cumulative = np.cumsum(weights)
    face_index = np.searchsorted(cumulative, rng.random(n_points) * cumulative[-1], side="right")
    face_index = np.minimum(face_index, faces.shape[0] - 1).astype(np.int64)

    # Uniform barycentric coordinates: fold the unit square onto the unit triangle.
    u = rng.random(n_points)
    v = rng.random(n_points)
    outside = u + v > 1.0
    u[outside] = 1.0 - u[outside]
    v[outside] = 1.0 - v[outside]
    corners = vertices[faces[face_index]]
    points = (
        corners[:, 0]
        + u[:, None] * (corners[:, 1] - corners[:, 0])
        + v[:, None] * (corners[:, 2] - corners[:, 0])
    )
    return SurfaceSample(points, normals_per_face[face_index]), face_index


def load_mesh(path: str | Path) -> TriangleMesh:
    """Read a triangle mesh file (OBJ, PLY, STL, ... anything ``trimesh`` reads).

    Vertices and faces are kept in file order (no merging or repair); polygons are
    triangulated by trimesh.

    Raises:
        MissingDependencyError (an ImportError): if ``trimesh`` is not installed.
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file holds no triangles.
    """
    require("trimesh", "train", "reading mesh files")
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    mesh = trimesh.load(str(path), force="mesh", process=False)
    faces = np.asarray(mesh.faces)
    if faces.size == 0:
        raise ValueError(f"{path}: no triangles in mesh file")
    return TriangleMesh(np.asarray(mesh.vertices), faces)


def sample_mesh_file(
    rng: np.random.Generator,
    path: str | Path,
    n_points: int,
    orient_outward: bool = False,
) -> SurfaceSample:
    """Sample ``n_points`` uniformly by area on the mesh in ``path``, with face normals.

    With ``orient_outward`` all normals are flipped when the mesh's signed volume is
    negative (only meaningful for closed or nearly closed meshes). Coordinates are
    returned in the file's units, not normalised.
    """
    mesh = load_mesh(path)
    sample, _ = sample_triangles(rng, mesh.vertices, mesh.faces, n_points)
    if orient_outward and mesh.signed_volume() < 0.0:
        sample = SurfaceSample(sample.points, -sample.normals)
    return SurfaceSample(sample.points, sample.normals, kind=f"mesh:{Path(path).stem}")
