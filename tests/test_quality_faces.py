"""The compiled search levels (pyramid_faces.py): every face-dimension assignment, ordered for the search."""

from __future__ import annotations

import itertools

import pytest

from services.quality.core.pyramid_faces import assignments

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)


@pytest.mark.parametrize(("n", "total"), [(1, 5), (2, 5), (3, 5), (4, 5), (5, 5), (2, 6), (4, 6), (5, 6)])
def test_assignments_are_every_dimension_split_by_decreasing_dimension(n: int, total: int) -> None:
    contacts, dims, levels = assignments(n, total)
    got = [
        tuple(zip(contacts[a, : levels[a]].tolist(), dims[a, : levels[a]].tolist(), strict=True))
        for a in range(levels.shape[0])
    ]
    want = []
    for split in itertools.product(range(4), repeat=n):
        if sum(split) == total:
            order = sorted((i for i in range(n) if split[i]), key=lambda i: -split[i])
            want.append(tuple((i, split[i]) for i in order))
    assert got == want
    assert all(d == 0 for a in range(levels.shape[0]) for d in dims[a, levels[a] :])
