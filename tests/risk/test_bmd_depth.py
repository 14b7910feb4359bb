"""``risk.bmd._depth_mm`` (the corpus's distance to its surface on its own bounding box) is scipy's Euclidean
distance transform of the whole search box, value for value, for any mask and voxel spacing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from lumbarload.risk.bmd import _depth_mm


@pytest.mark.evidence("law")
@settings(max_examples=60, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 24), st.integers(1, 24), st.integers(1, 24)),
    n_blobs=st.integers(0, 3),
    holes=st.floats(0.0, 0.3),
    spacing=st.sampled_from([(0.8, 0.8, 0.8), (1.0, 1.0, 1.0), (0.7, 0.7, 3.0), (0.5, 1.3, 2.1)]),
    seed=st.integers(0, 2**31 - 1),
)
def test_depth_equals_the_distance_transform_of_the_whole_box(shape, n_blobs, holes, spacing, seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros(shape, dtype=bool)
    for _ in range(n_blobs):
        lo = [int(rng.integers(0, n)) for n in shape]
        hi = [int(rng.integers(a, n)) + 1 for a, n in zip(lo, shape, strict=True)]
        mask[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] = True
    mask &= rng.random(shape) >= holes
    expected = ndimage.distance_transform_edt(mask, sampling=spacing)
    got = _depth_mm(mask, spacing)
    assert got.dtype == expected.dtype and got.shape == expected.shape
    assert np.array_equal(got, expected)
