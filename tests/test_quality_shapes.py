"""Contacts refined by the object's shape (issue 19): the shapes' nearest points, the contacts on
them, the cones about their normals, ``slipping``, the ``shape`` param and ``evaluate``'s ``axis``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.geometry import pose_matrix
from common.shapes import MAX_FACES, Shape, ShapeError, shape_of
from services.quality import evaluate, grasp_quality
from services.quality.core.contacts import Contact, ContactModel, contacts, slipping
from services.quality.core.evaluate import GraspInputError
from services.quality.params import QualityParams
from services.quality.score import grasp_of, score
from services.quality.service import contact_map

QUAT = (0.9, 0.1, -0.3, 0.2)  # a turned placement (normalised by Shape)
ORIGIN = (0.01, -0.02, 0.005)


def surface_samples(shape: Shape, n: int = 60) -> np.ndarray:
    """Points on the surface of a primitive in its own frame, on a grid about ``1 / n`` of its size apart."""
    t = np.linspace(-0.5, 0.5, n)
    if shape.kind == "sphere":
        k = np.arange(n * n) + 0.5  # a Fibonacci sphere
        polar, azimuth = np.arccos(1 - 2 * k / (n * n)), math.pi * (1 + 5**0.5) * k
        unit = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
        return shape.size[0] * unit
    if shape.kind == "box":
        a, b = np.meshgrid(t, t)
        faces = []
        for axis in range(3):
            for side in (-0.5, 0.5):
                face = np.zeros((a.size, 3))
                others = [i for i in range(3) if i != axis]
                face[:, axis], face[:, others[0]], face[:, others[1]] = side, a.ravel(), b.ravel()
                faces.append(face * np.asarray(shape.size))
        return np.concatenate(faces)
    radius, height = shape.size
    angle, z = np.meshgrid(np.linspace(0, 2 * math.pi, 2 * n, endpoint=False), t * height)
    side = np.stack([radius * np.cos(angle.ravel()), radius * np.sin(angle.ravel()), z.ravel()], axis=1)
    r, a = np.meshgrid(np.linspace(0, radius, n // 2), np.linspace(0, 2 * math.pi, 2 * n, endpoint=False))
    caps = [np.stack([r.ravel() * np.cos(a.ravel()), r.ravel() * np.sin(a.ravel()), np.full(r.size, h)], axis=1)
            for h in (-height / 2, height / 2)]  # fmt: skip
    return np.concatenate([side, *caps])


@pytest.mark.parametrize("kind, size", [("box", (0.045, 0.04, 0.03)), ("cylinder", (0.02, 0.08)), ("sphere", (0.015,))])
def test_nearest_is_the_closest_of_a_dense_surface_sampling(kind: str, size: tuple[float, ...]) -> None:
    """Placed and turned, inside and outside: the nearest point is on the surface, no sample is
    closer (up to the sampling's spacing), and the outward normal points from it to the point."""
    shape = Shape(kind, size, ORIGIN, QUAT)
    place = pose_matrix(ORIGIN, QUAT)
    samples = surface_samples(shape) @ place[:3, :3].T + place[:3, 3]  # in the frame the shape is placed in
    spacing = max(size) / (10 if kind == "sphere" else 30)  # the samples' largest gap, with room
    rng = np.random.default_rng(1)
    for point in place[:3, 3] + rng.uniform(-1.0, 1.0, (40, 3)) * max(size):
        surface, normal = shape.nearest(point)
        assert abs(shape.signed_distance(surface)[0]) < 1e-12  # on the surface
        assert np.linalg.norm(normal) == pytest.approx(1.0)
        brute = float(np.min(np.linalg.norm(samples - point, axis=1)))
        found = float(np.linalg.norm(surface - point))
        assert found <= brute + 1e-12 and brute - found < spacing, (kind, point)
        distance, _ = shape.signed_distance(point)
        assert abs(distance) == pytest.approx(found, abs=1e-12)
        if found > 1e-6:  # outside the normal points at the point, inside away from it
            assert np.allclose(normal * np.sign(distance), (point - surface) / found, atol=1e-9), (kind, point)


def test_a_mesh_of_a_box_gives_what_the_box_primitive_gives(tmp_path: Path) -> None:
    import trimesh

    size = (0.045, 0.04, 0.03)
    file = tmp_path / "carton.stl"
    trimesh.creation.box(extents=size).export(file)
    mesh = shape_of({"kind": "mesh", "file": str(file), "origin": list(ORIGIN), "quat": list(QUAT)})
    box = Shape("box", size, ORIGIN, QUAT)
    assert mesh is not None and mesh.kind == "mesh"
    rng = np.random.default_rng(2)
    for point in np.asarray(ORIGIN) + rng.uniform(-0.05, 0.05, (60, 3)):
        (s_mesh, n_mesh), (s_box, n_box) = mesh.nearest(point), box.nearest(point)
        # an STL file holds single-precision vertices: agreement to their rounding, ~1e-9 m
        assert np.allclose(s_mesh, s_box, atol=1e-8), point
        assert np.allclose(n_mesh, n_box, atol=1e-6), point
        assert mesh.signed_distance(point)[0] == pytest.approx(box.signed_distance(point)[0], abs=1e-8)
    assert shape_of(mesh.to_map()) == mesh  # kept by its file, as the state file keeps it


def test_a_mesh_over_the_face_cap_is_refused_naming_the_file(tmp_path: Path) -> None:
    import trimesh

    file = tmp_path / "fine.stl"
    sphere = trimesh.creation.icosphere(subdivisions=4)
    assert len(sphere.faces) > MAX_FACES
    sphere.export(file)
    with pytest.raises(ShapeError, match=r"^shape\.file: .*5,120 faces, more than 2,000"):
        shape_of({"kind": "mesh", "file": str(file), "origin": [0, 0, 0]})


@pytest.mark.parametrize(
    "value, sentence",
    [
        ({"kind": "box", "size": [0.04, 0.03], "origin": [0, 0, 0]}, "shape.size: a box needs 3 positive numbers"),
        ({"kind": "box", "size": [0.04, -0.03, 0.02], "origin": [0, 0, 0]}, "shape.size: a box needs 3 positive"),
        ({"kind": "sphere", "size": [0.01]}, "shape.origin: missing"),
        ({"kind": "cone", "size": [0.01], "origin": [0, 0, 0]}, "shape.kind: expected one of box, cylinder"),
        ({"kind": "sphere", "size": 0.01, "origin": [0, 0]}, "shape.origin: expected [x, y, z]"),
        (
            {"kind": "sphere", "size": 0.01, "origin": [0, 0, 0], "quat": [0, 0, 0, 0]},
            "shape.quat: expected a non-zero",
        ),
        ({"kind": "sphere", "size": 0.01, "origin": [0, 0, 0], "colour": "red"}, "shape.colour: unknown field"),
        ({"kind": "mesh", "file": "/no/such.stl", "origin": [0, 0, 0]}, "shape.file: no mesh file"),
        ("box", "shape: expected null or a map"),
    ],
)
def test_a_bad_shape_param_is_one_sentence_naming_the_field(value: object, sentence: str) -> None:
    params = QualityParams(mu=0.4)
    with pytest.raises(ValueError) as caught:
        params.updated({"mu": 0.3, "shape": value})
    assert str(caught.value).startswith(sentence), str(caught.value)
    assert params.mu == 0.4 and params.shape is None  # nothing changed


def test_the_shape_param_round_trips_through_its_map() -> None:
    """The map is what quality/params replies and the state file keeps: read back, the same shape;
    a change of mu keeps it, null removes it."""
    spec = {"kind": "cylinder", "size": [0.02, 0.08], "origin": [0.0, 0.0, -0.04], "quat": [0.7071068, 0, 0.7071068, 0]}
    params = QualityParams().updated({"shape": spec})
    assert params.shape == Shape("cylinder", (0.02, 0.08), (0.0, 0.0, -0.04), (0.7071068, 0.0, 0.7071068, 0.0))
    again = QualityParams().updated(params.to_map())
    assert again == params and again.to_map()["shape"] == params.to_map()["shape"]
    assert params.updated({"mu": 0.2}).shape == params.shape
    assert params.updated({"shape": None}).shape is None
    assert QualityParams().to_map()["shape"] is None


MODEL = ContactModel(dome_radius=0.012)
Q = np.deg2rad([-5, 26, 58, 51, 5, 27, 59, 51, 0, 0, 10, 10, 77, 10, 68, 11])
FINGERS3 = ("index", "middle", "thumb")
POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # the object frame is the palm frame


def test_a_contact_with_a_shape_is_the_face_point_under_the_dome_with_the_face_normal() -> None:
    """A box whose top face lies 9 mm under the index dome's centre (a 3 mm press of the 12 mm
    dome): the contact is the face point straight under the centre and the cone axis the face's
    inward normal, whichever way the force leans; without the shape, the dome estimate."""
    centre = MODEL.sensor_frames(Q)[0, :3, 3]
    size = (0.1, 0.1, 0.02)
    box = Shape("box", size, tuple(centre - [0.0, 0.0, 0.009 + size[2] / 2]))
    forces = {"index": [0.3, -0.2, 1.5]}  # leaning 13 deg off the sensor's +z
    found, states = contacts(MODEL, Q, forces, POSE, shape=box)
    assert states["index"] == "contact" and len(found) == 1
    (c,) = found
    assert np.allclose(c.position, centre - [0.0, 0.0, 0.009], atol=1e-12)
    assert np.allclose(c.normal, [0.0, 0.0, -1.0], atol=1e-12)
    plain, _ = contacts(MODEL, Q, forces, POSE)
    assert plain[0].normal is None and np.allclose(plain[0].force, c.force)
    expected = centre + 0.012 * c.force / np.linalg.norm(c.force)
    assert np.allclose(plain[0].position, expected, atol=1e-12)


def test_slipping_is_a_force_outside_the_friction_cone_about_the_normal() -> None:
    mu = 0.4  # atan(0.4) = 21.8 deg
    normal = np.array([0.0, 0.0, -1.0])
    for angle, slips in ((0.0, False), (20.0, False), (23.0, True), (80.0, True)):
        a = math.radians(angle)
        force = 2.0 * np.array([math.sin(a), 0.0, -math.cos(a)])
        contact = Contact("index", np.zeros(3), force, 0.0, normal)
        assert slipping(contact, mu) is slips, angle
        shown = contact_map(contact, mu)
        assert shown["slipping"] is slips and shown["normal"] == [0.0, 0.0, -1.0]
    dome = Contact("index", np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.0)
    assert slipping(dome, mu) is None and "normal" not in contact_map(dome, mu)


def tripod() -> list[Contact]:
    """Three contacts on a 4 cm cube (receiver at its centre), the forces off the normals."""
    points = np.array([[0.02, 0.005, 0.0], [-0.02, 0.008, 0.004], [0.0, -0.02, -0.003]])
    normals = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    forces = 1.5 * normals + np.array([[0.0, 0.3, 0.1], [0.0, -0.2, 0.3], [0.25, 0.0, -0.2]])
    return [Contact(f, p, force, 0.1, n) for f, p, force, n in zip(FINGERS3, points, forces, normals, strict=True)]


@pytest.mark.core
def test_evaluate_axis_normal_scores_the_cones_about_the_normals() -> None:
    found = tripod()
    grasp = grasp_of(found, QualityParams(mu=0.5), [0.0, 0.0, 0.0])
    assert grasp["axis"] == "normal" and all("normal" in c for c in grasp["contacts"])
    positions, normals = np.array([c.position for c in found]), np.array([c.normal for c in found])
    magnitudes = np.linalg.norm([c.force for c in found], axis=1)
    expected = grasp_quality(positions, normals, 0.5, 6, 1.0, np.zeros(3), magnitudes)
    out = evaluate(grasp)
    assert out["unit"]["q_lrw"] == pytest.approx(expected.unit.q_lrw, rel=1e-12)
    assert out["measured"]["q_lrw_sum"] == pytest.approx(expected.measured.q_lrw_sum, rel=1e-12)
    by_force = evaluate({**grasp, "axis": "force"})
    assert by_force == evaluate({k: v for k, v in grasp.items() if k != "axis"})  # "force" is the default
    assert abs(by_force["unit"]["q_lrw"] - out["unit"]["q_lrw"]) > 1e-4  # the axis matters here
    # the service's fast path (no measures) gives what evaluate gives
    fast = score(found, QualityParams(mu=0.5), [0.0, 0.0, 0.0])
    assert fast["unit"]["q_lrw"] == pytest.approx(out["unit"]["q_lrw"], rel=1e-12)
    with pytest.raises(GraspInputError, match=r'^contacts\[1\]\.normal: required with "axis": "normal"'):
        evaluate({**grasp, "contacts": [grasp["contacts"][0], {"position": [0, 0, 0], "force": [1, 0, 0]}]})
    with pytest.raises(GraspInputError, match=r"^axis: expected one of force, normal, got 'surface'"):
        evaluate({**grasp, "axis": "surface"})
