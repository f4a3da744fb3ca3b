"""Scanned fruit: a closed triangle mesh, star-shaped about its volume centroid (SPEC §12).

:func:`load_mesh` reads an STL/OBJ/PLY file with trimesh, refuses meshes that are not one closed
shell, have more than :data:`MAX_FACES` faces, or are not star-shaped about their centroid, moves the centroid to the origin of the fruit frame and
scales the mesh to the unit sphere's volume, so that ``radius`` (the radius of the sphere of equal
volume) sizes it as it sizes a sphere. :func:`mesh_contacts` maps contact coordinates (lat, lon)
to the surface along the ray from the centroid, with normals interpolated from the vertex normals
over the hit triangle (continuous across edges): batched, and differentiable within a triangle.

Star-shaped is checked as: every face's plane has the centroid strictly on its inner side,
``(v − c) · n_face > 0``. For a closed, consistently oriented surface this makes every crossing
of a ray from c an exit, so each ray meets the surface exactly once.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .contact import contact_normal, surface_frame

MAX_FACES = 50_000  # every contact tests every face: beyond this a mesh costs more than it resolves
STAR_MARGIN = 1e-6  # the centroid's least distance from a face plane, relative to the mesh's size


class MeshError(ValueError):
    """A mesh that cannot be a fruit surface (not readable, not closed, not star-shaped)."""


@dataclass(frozen=True, eq=False)
class FruitMesh:
    """A fruit surface of unit equal-volume radius, centroid at the origin (NumPy float64).

    Attributes:
      vertices: ``(V, 3)``; faces: ``(F, 3)`` int, outward (counter-clockwise) winding.
      vertex_normals: ``(V, 3)`` unit, area-weighted means of the faces' normals.
      radius: the equal-volume radius of the file's mesh in metres (after ``scale``).
      inertia: ``(3, 3)`` inertia of the unit mesh per unit mass (kg m² / kg at radius 1 m).
      digest: SHA-256 of the unit mesh's arrays (hash and equality: a static argument of jit).
      source: the file it came from.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    radius: float
    inertia: np.ndarray
    digest: str
    source: str = ""

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return isinstance(other, FruitMesh) and other.digest == self.digest

    def __repr__(self):
        return f"FruitMesh({self.source!r}, {len(self.faces)} faces, r {self.radius:.4g} m, {self.digest[:12]})"

    @property
    def triangles(self) -> np.ndarray:
        """``(F, 3, 3)``: each face's three vertices."""
        return self.vertices[self.faces]


def load_mesh(path, scale: float = 1.0) -> FruitMesh:
    """Read, check and normalise a fruit mesh (``scale``: the file's units to metres)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{str(path)!r}: no such file")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds on foreign files
        raise MeshError(f"{str(path)!r}: not a readable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 4:
        raise MeshError(f"{str(path)!r}: no triangles to read")
    if len(mesh.faces) > MAX_FACES:
        raise MeshError(f"{str(path)!r}: {len(mesh.faces):,} faces, above the {MAX_FACES:,} a fruit mesh may have "
                        "(every contact tests every face); decimate it first (e.g. trimesh's "
                        "simplify_quadric_decimation)")
    shells = mesh.body_count  # connected pieces (by shared vertices)
    if shells != 1:
        raise MeshError(f"{str(path)!r}: {shells} separate shells; a fruit surface is one closed shell")
    if not mesh.is_watertight:
        raise MeshError(f"{str(path)!r}: not closed (it has holes or open edges); a fruit surface must be watertight")
    if not mesh.is_winding_consistent:
        raise MeshError(f"{str(path)!r}: its faces' winding is inconsistent")
    if mesh.volume < 0:
        mesh.invert()
    mesh.apply_scale(float(scale))
    centre = np.asarray(mesh.center_mass, float)
    r_eq = (3.0 * float(mesh.volume) / (4.0 * np.pi)) ** (1.0 / 3.0)
    V = (np.asarray(mesh.vertices, float) - centre) / r_eq
    F = np.asarray(mesh.faces, np.int64)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    reach = np.sum(tri[:, 0] * n, -1)  # the centroid's distance to each face plane, inside positive
    if np.min(reach) <= STAR_MARGIN:
        bad = int(np.sum(reach <= STAR_MARGIN))
        raise MeshError(f"{str(path)!r}: not star-shaped about its centroid ({bad} of {len(F)} faces face away from "
                        "it), so a contact's ray from the centroid would meet the surface more than once")
    unit = trimesh.Trimesh(V, F, process=False)
    vn = np.asarray(unit.vertex_normals, float)
    inertia = np.asarray(unit.moment_inertia, float) / float(unit.volume)  # per unit mass at density 1/volume
    digest = hashlib.sha256(V.astype("<f8").tobytes() + F.astype("<i8").tobytes()).hexdigest()
    return FruitMesh(V, F, vn, r_eq, inertia, digest, str(path))


def mesh_contacts(mesh: FruitMesh, semi_axes, lat, lon):
    """Contact positions ``(*, 3)`` and frames ``R_OC (*, 3, 3)`` on ``mesh`` scaled by ``semi_axes (*, 3)``
    along x, y, z (``radius · axis_scale``; a uniform scale for a mesh at its own proportions).

    Each contact's ray ``t d`` (``d`` the sphere's normal at (lat, lon)) is intersected with every
    triangle (Möller–Trumbore); the triangle kept is the one the ray passes through most centrally
    (largest least barycentric coordinate with t > 0), so a ray along an edge picks one of its two.
    The normal is the barycentric mean of the (scaled) vertex normals; the frame is the ellipsoid's
    construction (:func:`jaxgrasp.model.contact.ellipsoid_contacts`) with that normal.
    """
    lat, lon = jnp.broadcast_arrays(jnp.asarray(lat, dtype=float), jnp.asarray(lon, dtype=float))
    s = jnp.asarray(semi_axes, dtype=lat.dtype)[..., None, None, :]  # (*, 1, 1, 3) against (*, k, F, 3)
    tri = jnp.asarray(mesh.triangles, lat.dtype)  # (F, 3, 3)
    v0, v1, v2 = tri[:, 0] * s, tri[:, 1] * s, tri[:, 2] * s
    d = contact_normal(lat, lon)[..., None, :]  # (*, k, 1, 3)
    e1, e2 = v1 - v0, v2 - v0
    p = jnp.cross(d, e2)
    det = jnp.sum(e1 * p, -1)
    inv = 1.0 / jnp.where(jnp.abs(det) > 0, det, 1.0)
    tv = -v0
    u = jnp.sum(tv * p, -1) * inv
    q = jnp.cross(tv, e1)
    v = jnp.sum(d * q, -1) * inv
    t = jnp.sum(e2 * q, -1) * inv
    score = jnp.where((t > 0) & (det != 0), jnp.minimum(jnp.minimum(u, v), 1.0 - u - v), -jnp.inf)
    j = jnp.argmax(score, axis=-1)  # (*, k)
    pick = lambda a: jnp.take_along_axis(a, j[..., None], axis=-1)[..., 0]  # noqa: E731
    tj, uj, vj = pick(t), pick(u), pick(v)
    pos = tj[..., None] * d[..., 0, :]
    vn = jnp.asarray(mesh.vertex_normals, lat.dtype)[jnp.asarray(mesh.faces)]  # (F, 3, 3)
    sn = s[..., 0, :, :]  # (*, 1, 3): normals transform by the inverse scale
    nj = [jnp.take(vn[:, c], j, axis=0) / sn for c in range(3)]  # (*, k, 3) each
    n = (1.0 - uj - vj)[..., None] * nj[0] + uj[..., None] * nj[1] + vj[..., None] * nj[2]
    return pos, surface_frame(n / jnp.linalg.norm(n, axis=-1, keepdims=True), lat, lon)
