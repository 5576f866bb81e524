"""Geometry kernels of the compiled search: arcs on a circle, the value bound, the normal fan."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from services.quality.core import facet_search
from services.quality.core.wrenches import pyramid_forces, pyramid_frames

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

FULL = (0, 0.0, 0.0, 0.0, 0.0)
EMPTY = 2


def on_arc(arc, z: np.ndarray, slack: float) -> bool:
    return bool(facet_search._arc_sides(arc, z[0], z[1], slack * slack * float(z @ z))[0])


def angles(k: int) -> np.ndarray:
    t = np.linspace(0.0, 2 * np.pi, k, endpoint=False)
    return np.stack([np.cos(t), np.sin(t)], axis=1)


@pytest.mark.parametrize("seed", range(20))
def test_clipped_arc_holds_every_direction_that_passes_the_tests(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tests = rng.normal(size=(int(rng.integers(1, 5)), 2))
    arc = FULL
    for a, b in tests:
        arc = facet_search._clip(arc, a, b, facet_search.SLACK)
    for z in angles(720):
        if np.all(tests @ z >= 0.0):
            assert arc[0] != EMPTY and on_arc(arc, z, facet_search.SLACK)
    if arc[0] != EMPTY:  # and nothing far outside the tests is on it
        for z in angles(720):
            if np.any(tests @ z < -0.01 * np.linalg.norm(tests, axis=1)):
                assert not on_arc(arc, z, facet_search.SLACK)


def test_a_half_circle_cut_by_the_opposite_half_plane_is_empty() -> None:
    g = np.array([0.3, -0.7])
    half = facet_search._clip(FULL, g[0], g[1], facet_search.SLACK)
    assert facet_search._clip(half, -2.0 * g[0], -2.0 * g[1], facet_search.SLACK)[0] == EMPTY
    assert facet_search._clip(half, 2.0 * g[0], 2.0 * g[1], facet_search.SLACK) == half
    # not exactly opposite: the thin wedge that remains is kept (inside the slack, conservatively)
    c, s = np.cos(1e-6), np.sin(1e-6)
    turned = -np.array([c * g[0] - s * g[1], s * g[0] + c * g[1]])
    assert facet_search._clip(half, turned[0], turned[1], facet_search.SLACK)[0] != EMPTY


@pytest.mark.parametrize("seed", range(20))
def test_arc_min_is_a_lower_bound_of_the_linear_function_on_the_arc(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    arc = FULL
    for a, b in rng.normal(size=(int(rng.integers(1, 4)), 2)):
        arc = facet_search._clip(arc, a, b, facet_search.SLACK)
    if arc[0] == EMPTY:
        return
    g = rng.normal(size=2)
    bound = facet_search._arc_min(arc, g[0], g[1], facet_search.SLACK)
    values = [g @ z for z in angles(3600) if on_arc(arc, z, facet_search.SLACK)]
    assert values and bound <= min(values)
    assert min(values) - bound <= 0.01 * np.linalg.norm(g)  # and not far below it


def projected_pyramid(rng: np.random.Generator, m: int, mu: float) -> np.ndarray:
    """Edges (apex edges, then base edges) of a friction pyramid mapped to R^3 by a random linear map."""
    forces = pyramid_forces(pyramid_frames(rng.normal(size=(1, 3))), mu, m)[0]
    apex = forces @ rng.normal(size=(3, 3)).T
    return np.concatenate([apex, np.roll(apex, -1, axis=0) - apex])


@pytest.mark.parametrize(("m", "seed"), [(m, seed) for m in (3, 4, 6, 8) for seed in range(5)])
def test_fan_normals_are_the_outward_facet_normals_of_the_projected_pyramid(m: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    edges = projected_pyramid(rng, m, 0.6)
    normals = np.zeros((2 * m + 1, 3))
    assert facet_search._fan_normals(edges, m, normals)
    vertices = np.concatenate([np.zeros((1, 3)), edges[:m]])
    hull = ConvexHull(vertices)
    outward = hull.equations[:, :3]
    for f in range(m + 1):  # side triangles (0, a_f, a_f+1), then the base
        assert np.max(outward @ normals[f]) == pytest.approx(1.0, abs=1e-9)  # a unit facet normal
        face = [0, f + 1, (f + 1) % m + 1] if f < m else list(range(1, m + 1))
        heights = vertices @ normals[f]
        assert np.allclose(heights[face], heights.max(), atol=1e-9)  # of that face


def test_fan_normals_refuse_a_flat_projection() -> None:
    rng = np.random.default_rng(7)
    edges = projected_pyramid(rng, 6, 0.6)
    flat = edges.copy()
    flat[:, 2] = 0.5 * flat[:, 0] - flat[:, 1]  # every edge in one plane
    assert not facet_search._fan_normals(flat, 6, np.zeros((13, 3)))
    assert not facet_search._fan_normals(projected_pyramid(rng, 6, 0.0), 6, np.zeros((13, 3)))  # mu = 0


@pytest.mark.parametrize(("m", "seed"), [(m, seed) for m in (3, 5, 8) for seed in range(4)])
def test_fan_arc_is_where_the_edge_supports_the_projected_pyramid(m: int, seed: int) -> None:
    rng = np.random.default_rng(50 + seed)
    edges = projected_pyramid(rng, m, 0.5)
    normals = np.zeros((2 * m + 1, 3))
    assert facet_search._fan_normals(edges, m, normals)
    vertices = np.concatenate([np.zeros((1, 3)), edges[:m]])
    ends = [(0, j + 1) for j in range(m)] + [(j + 1, (j + 1) % m + 1) for j in range(m)]
    for j, (a, b) in enumerate(ends):
        x = edges[j] / np.linalg.norm(edges[j])
        q = np.cross(x, [1.0, 0.0, 0.0] if abs(x[0]) < 0.9 else [0.0, 1.0, 0.0])
        q /= np.linalg.norm(q)
        p = np.cross(x, q)
        arc = facet_search._fan_arc(normals, j, m, *q, *p)
        assert arc[0] == 1  # an arc
        for z in angles(720):
            u = z[0] * q + z[1] * p
            heights = vertices @ u
            gap = heights.max() - max(heights[a], heights[b])
            if gap > 1e-3:
                assert not on_arc(arc, z, 0.0)  # the edge does not support u
            elif np.sort(heights)[-3] < heights.max() - 1e-3:
                assert on_arc(arc, z, 0.0)  # it does, clear of the arc's ends
