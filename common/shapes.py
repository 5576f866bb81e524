"""Rigid object shapes (box, cylinder, sphere, triangle mesh) placed in an object frame: signed
distance, the nearest surface point and the outward normal there.

Shared by the world simulator (its contact physics) and the quality service (contacts refined by
the object's shape, docs/quality.md). A shape is centred at its own origin with its axes; ``size``
is the full size (box: [x, y, z]; cylinder: radius, height along z; sphere: radius); a mesh is
read from a file (trimesh, metres). ``origin`` and ``quat`` ([w, x, y, z], common/geometry.py) place
the shape's frame in the frame its points are given in (the object's receiver frame); the default
is the identity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError
from common.geometry import pose_matrix

PRIMITIVES = {"box": 3, "cylinder": 2, "sphere": 1}  # kind -> numbers in ``size``
SHAPES = (*PRIMITIVES, "mesh")
#: faces a mesh may have: its nearest point is a scan over every face (no spatial index), for each
#: contact of each set; 2,000 faces took about 0.8 ms a contact (trimesh.triangles.closest_point)
MAX_FACES = 2000
#: a point this close to the surface (m) takes the face's normal, not the direction to the point
_ON_SURFACE = 1e-12
_FIELDS = ("kind", "size", "file", "origin", "quat")


class ShapeError(ConfigError):
    """A shape that cannot be used; ``field`` names the offending field (``size``, ``file``, ...)."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


def _numbers(value: Any, n: int, name: str, what: str) -> tuple[float, ...]:
    ok = isinstance(value, list | tuple) and len(value) == n
    ok = ok and all(not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v) for v in value)
    if not ok:
        raise ShapeError(name, f"expected {what}, got {value!r}")
    return tuple(float(v) for v in value)


@dataclass(frozen=True)
class Shape:
    """A shape placed in a frame. ``triangles`` (F, 3, 3), in the shape's own frame, is read from
    ``file`` for a mesh (or given). ShapeError names the bad field."""

    kind: str
    size: tuple[float, ...] = ()
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    file: str | None = None
    triangles: np.ndarray | None = field(default=None, repr=False, compare=False)
    _rotation: np.ndarray = field(init=False, repr=False, compare=False)
    _normals: np.ndarray | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in SHAPES:
            raise ShapeError("kind", f"{self.kind!r} is not one of {', '.join(SHAPES)}")
        if self.kind in PRIMITIVES:
            n = PRIMITIVES[self.kind]
            if len(self.size) != n or not all(math.isfinite(s) and s > 0 for s in self.size):
                raise ShapeError("size", f"a {self.kind} needs {n} positive number{'s' if n > 1 else ''}")
        _numbers(list(self.origin), 3, "origin", "[x, y, z] in metres")
        quat = np.array(_numbers(list(self.quat), 4, "quat", "[qw, qx, qy, qz]"))
        norm = float(np.linalg.norm(quat))
        if not norm > 0.0:
            raise ShapeError("quat", "expected a non-zero quaternion [qw, qx, qy, qz]")
        object.__setattr__(self, "quat", tuple(float(q) for q in quat / norm))
        object.__setattr__(self, "_rotation", pose_matrix(self.origin, quat)[:3, :3].copy())
        object.__setattr__(self, "_normals", None)
        if self.kind == "mesh":
            triangles = self.triangles if self.triangles is not None else load_mesh(self.file)
            triangles = np.ascontiguousarray(triangles, dtype=np.float64)
            normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
            lengths = np.linalg.norm(normals, axis=1)
            keep = lengths > 0.0  # degenerate faces have no normal and no area
            if not keep.any():
                raise ShapeError("file", "the mesh has no face with an area")
            object.__setattr__(self, "triangles", triangles[keep])
            object.__setattr__(self, "_normals", normals[keep] / lengths[keep, None])

    def to_map(self) -> dict[str, Any]:
        """The map :func:`shape_of` reads back (a mesh by its file)."""
        out: dict[str, Any] = {"kind": self.kind}
        if self.kind == "mesh":
            out["file"] = self.file
        else:
            out["size"] = list(self.size)
        out["origin"] = list(self.origin)
        if self.quat != (1.0, 0.0, 0.0, 0.0):
            out["quat"] = list(self.quat)
        return out

    def _local(self, point: np.ndarray) -> np.ndarray:
        return self._rotation.T @ (np.asarray(point, dtype=np.float64) - np.asarray(self.origin))

    def signed_distance(self, point: np.ndarray) -> tuple[float, np.ndarray]:
        """Distance from ``point`` (3,) to the surface (negative inside) and the outward unit
        normal there, both in the frame the shape is placed in."""
        distance, normal, _ = self._closest(self._local(point))
        return distance, self._rotation @ normal

    def nearest(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The surface point (3,) nearest to ``point`` (3,) and the outward unit normal (3,) there,
        in the frame the shape is placed in; from inside as from outside."""
        _, normal, surface = self._closest(self._local(point))
        return self._rotation @ surface + np.asarray(self.origin), self._rotation @ normal

    def _closest(self, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Signed distance, outward normal and nearest surface point, in the shape's own frame."""
        if self.kind == "mesh":
            return _mesh(p, self.triangles, self._normals)  # type: ignore[arg-type]
        if self.kind == "sphere":
            norm = float(np.linalg.norm(p))
            normal = p / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
            distance = norm - self.size[0]
        elif self.kind == "box":
            distance, normal = _box(p, np.asarray(self.size) / 2.0)
        else:
            radius, height = self.size
            radial = float(np.hypot(p[0], p[1]))
            distance, n2 = _box(np.array([radial, p[2]]), np.array([radius, height / 2.0]))
            axis = p[:2] / radial if radial > 1e-12 else np.array([1.0, 0.0])
            normal = np.array([n2[0] * axis[0], n2[0] * axis[1], n2[1]])
        return distance, normal, p - distance * normal


def _box(point: np.ndarray, half: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed distance and normal of an axis-aligned box of half extents ``half`` (any dimension)."""
    q = np.abs(point) - half
    sign = np.where(point < 0, -1.0, 1.0)
    outside = np.maximum(q, 0.0)
    out_norm = float(np.linalg.norm(outside))
    if out_norm > 0:
        return out_norm, sign * outside / out_norm
    axis = int(np.argmax(q))
    normal = np.zeros_like(point, dtype=np.float64)
    normal[axis] = sign[axis]
    return float(q[axis]), normal


def _mesh(p: np.ndarray, triangles: np.ndarray, normals: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Signed distance, outward normal and nearest point of a triangle mesh, by a scan of its faces.

    Outside or inside is read from the nearest face's normal (of the faces that tie for nearest,
    at an edge or a vertex, the one the point lies most clearly in front of or behind); the normal
    is the direction from the surface point to ``p`` (the distance's gradient, also at an edge),
    or the face's own normal for a point on the surface.
    """
    from trimesh.triangles import closest_point

    points = closest_point(triangles, np.tile(p, (len(triangles), 1)))
    offsets = p - points
    squared = np.einsum("ij,ij->i", offsets, offsets)
    best = float(squared.min())
    distance = math.sqrt(best)
    scale = float(np.abs(triangles).max())
    ties = np.flatnonzero(np.sqrt(squared) <= distance + 1e-9 * scale)
    sides = normals[ties] @ offsets[ties[0]]
    face = int(ties[int(np.argmax(np.abs(sides)))])
    surface = points[ties[0]]
    outside = float(normals[face] @ offsets[ties[0]]) >= 0.0
    if distance > _ON_SURFACE:
        normal = offsets[ties[0]] / distance * (1.0 if outside else -1.0)
    else:
        normal = normals[face].copy()
    return (distance if outside else -distance), normal, surface


def load_mesh(file: str | None) -> np.ndarray:
    """(F, 3, 3) triangles of the mesh in ``file`` (any format trimesh reads, metres); ShapeError
    naming ``file`` when it is missing, unreadable, empty or over MAX_FACES faces."""
    if not file:
        raise ShapeError("file", "a mesh needs the path of a mesh file (STL, OBJ, PLY, ...)")
    import trimesh

    path = Path(file).expanduser()
    if "\0" in file or not path.is_file():
        raise ShapeError("file", f"no mesh file {str(path)!r}")
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many kinds for a file it cannot parse
        raise ShapeError(
            "file", f"{str(path)!r} is not a mesh trimesh can read ({type(exc).__name__}: {exc})"
        ) from None
    faces = len(getattr(mesh, "faces", ()))
    if faces == 0:
        raise ShapeError("file", f"{str(path)!r} holds no triangles")
    if faces > MAX_FACES:
        raise ShapeError(
            "file",
            f"{str(path)!r} has {faces:,} faces, more than {MAX_FACES:,} (every contact scans them all); "
            "simplify the mesh or use a primitive",
        )
    return np.asarray(mesh.triangles, dtype=np.float64)  # type: ignore[attr-defined]


def shape_of(value: Any) -> Shape | None:
    """A placed shape from its map (config, quality/params, the state file), None for None:
    ``{"kind": box|cylinder|sphere, "size": [...], "origin": [x, y, z], "quat"?: [qw, qx, qy, qz]}``
    or ``{"kind": "mesh", "file": path, "origin": ..., "quat"?: ...}``; ShapeError names the field
    as ``shape.<field>``."""
    if value is None:
        return None
    if not isinstance(value, Mapping):
        example = '{"kind": "box", "size": [0.04, 0.04, 0.03], "origin": [0, 0, 0]}'
        raise ShapeError("shape", f"expected null or a map such as {example}")
    unknown = sorted(set(value) - set(_FIELDS))
    if unknown:
        raise ShapeError(f"shape.{unknown[0]}", f"unknown field (known: {', '.join(_FIELDS)})")
    try:
        kind = value.get("kind")
        if kind not in SHAPES:
            raise ShapeError("kind", f"expected one of {', '.join(SHAPES)}, got {kind!r}")
        if "origin" not in value:
            raise ShapeError("origin", "missing: the shape's origin in the object (receiver) frame, [x, y, z] m")
        origin = _numbers(value["origin"], 3, "origin", "[x, y, z] in metres")
        quat = _numbers(value.get("quat", [1.0, 0.0, 0.0, 0.0]), 4, "quat", "[qw, qx, qy, qz]")
        if kind == "mesh":
            if "size" in value:
                raise ShapeError("size", "a mesh takes its size from its file")
            file = value.get("file")
            if not isinstance(file, str) or not file or "\0" in file:
                raise ShapeError("file", "a mesh needs the path of a mesh file (STL, OBJ, PLY, ...)")
            path = str(Path(file).expanduser().resolve())
            return Shape("mesh", (), (origin[0], origin[1], origin[2]), (quat[0], quat[1], quat[2], quat[3]), path)
        if "file" in value:
            raise ShapeError("file", f"only a mesh is read from a file, not a {kind}")
        size: Any = value.get("size")
        n = PRIMITIVES[kind]
        if isinstance(size, int | float) and not isinstance(size, bool):
            size = [size]
        if not isinstance(size, list | tuple) or any(
            isinstance(s, bool) or not isinstance(s, int | float) for s in size
        ):
            raise ShapeError("size", f"a {kind} needs {n} positive number{'s' if n > 1 else ''}")
        return Shape(kind, tuple(float(s) for s in size), (origin[0], origin[1], origin[2]),
                     (quat[0], quat[1], quat[2], quat[3]))  # fmt: skip
    except ShapeError as exc:
        where = exc.field if exc.field.startswith("shape") else f"shape.{exc.field}"
        raise ShapeError(where, exc.problem) from None
