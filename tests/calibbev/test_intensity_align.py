"""NID between LiDAR intensity and image grey (calibbev.intensity_align): equalisation, the information distance's
closed forms, and the solve on a synthetic textured wall whose LiDAR intensity is the image's grey."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibbev.aggregate import residuals
from calibbev.edge_align import _exp
from calibbev.errors import BadInputError
from calibbev.intensity_align import NidProblem, equalised, intensity_view

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def test_equalised_is_the_rank():
    x = np.array([5.0, 1.0, 3.0, 3.0, 9.0])
    np.testing.assert_allclose(equalised(x), [0.75, 0.0, 0.375, 0.375, 1.0])
    assert equalised(np.array([2.0])).tolist() == [0.0]
    # invariant to any increasing map of the intensities (a LiDAR's scale does not matter)
    y = np.random.default_rng(0).gamma(2.0, size=200)
    np.testing.assert_allclose(equalised(y), equalised(np.log1p(y) * 7 + 3))


def _texture() -> np.ndarray:
    rng = np.random.default_rng(1)
    small = rng.integers(0, 255, (24, 32)).astype(np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (320, 240), interpolation=cv2.INTER_CUBIC), (0, 0), 2.0)


def _wall_views(n: int = 2) -> list:
    """A textured wall at z = 8 m filling the image; the LiDAR returns on it carry the image's grey as intensity
    (the camera frame is the LiDAR frame: c_T_a = I)."""
    img = _texture()
    rng = np.random.default_rng(2)
    views = []
    for _ in range(n):
        u, v = rng.uniform(0, 319, 6000), rng.uniform(0, 239, 6000)
        z = 8.0
        xyz = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, np.full(len(u), z)], 1)
        grey = cv2.remap(img.astype(np.float32), u.astype(np.float32)[None], v.astype(np.float32)[None],
                         cv2.INTER_LINEAR)[0]
        views.append(intensity_view(np.eye(4), K, img, np.c_[xyz, grey]))
    return views


def test_nid_is_lowest_where_intensity_and_grey_agree():
    problem = NidProblem(_wall_views(), blur_px=(0.0,))
    at = problem.cost(np.eye(4))
    assert 0.0 <= at < 0.75
    for axis in range(3):
        xi = np.zeros(6)
        xi[axis] = math.radians(1.0)
        assert problem.cost(_exp(xi)) > at + 0.05


def test_nid_of_unrelated_values_is_near_one():
    views = _wall_views(1)
    views[0].inten = np.random.default_rng(5).permutation(views[0].inten)
    assert NidProblem(views, blur_px=(0.0,)).cost(np.eye(4)) > 0.95


def test_the_solve_recovers_a_small_rotation():
    problem = NidProblem(_wall_views(), blur_px=(3.0, 0.0))
    start = _exp(np.r_[np.radians([0.4, -0.6, 0.3]), 0.0, 0.0, 0.0])
    T = problem.solve(start, step_deg=1.0, rotation_only=True, max_evals=400)
    rot, _ = residuals(T[None], np.eye(4))
    assert rot[0] < 0.1, rot
    assert problem.cost(T) < problem.cost(start)


def test_bad_input():
    with pytest.raises(BadInputError, match="intensity"):
        intensity_view(np.eye(4), K, _texture(), np.zeros((10, 3)))
    with pytest.raises(BadInputError, match="at least one view"):
        NidProblem([])
