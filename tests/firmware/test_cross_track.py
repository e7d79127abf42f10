"""The cross-track error (metrics.path_errors) is the k-d tree's definition, computed by
the compiled grid search: the same values bit for bit, at the figure-8's crossing (where a
search along the path would keep to the wrong branch), at ties and far from the path."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tmrctl.firmware import metrics, nearest
from tmrctl.firmware.control.reference import Figure8


@pytest.fixture(autouse=True)
def _compiled_search():
    """The grid search itself under test (a cold cache would leave it to the k-d tree)."""
    nearest.compile_now()
    assert nearest.ready()


def kd_tree_cross_track(x, y, x_d, y_d):
    """The definition: the nearest reference sample by a k-d tree, then the nearer of the
    two segments that meet there (the metric as it was first written)."""
    pts = np.stack([x_d, y_d], 1)
    pts = pts[np.isfinite(pts).all(1)]
    p = np.stack([x, y], 1)
    _, i = cKDTree(pts).query(p)
    best = np.full(len(x), np.inf)
    for j0 in (i - 1, i):
        j0 = np.clip(j0, 0, len(pts) - 2)
        a, b = pts[j0], pts[j0 + 1]
        ab = b - a
        L2 = np.einsum("ij,ij->i", ab, ab)
        u = np.where(L2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1), 0)
        u = np.clip(u, 0.0, 1.0)
        best = np.minimum(best, np.hypot(*(p - a - u[:, None] * ab).T))
    return best


def segment_distance(x_d, y_d, i, x, y):
    """The distance to the two segments at sample ``i``, as path_errors takes it."""
    pts, p = np.stack([x_d, y_d], 1), np.stack([x, y], 1)
    best = np.full(len(x), np.inf)
    for j0 in (i - 1, i):
        j0 = np.clip(j0, 0, len(pts) - 2)
        a, ab = pts[j0], pts[j0 + 1] - pts[j0]
        L2 = np.einsum("ij,ij->i", ab, ab)
        u = np.where(L2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1), 0)
        u = np.clip(u, 0.0, 1.0)
        best = np.minimum(best, np.hypot(*(p - a - u[:, None] * ab).T))
    return best


def figure8(rate_hz: float = 500.0):
    tr = Figure8()
    t = np.arange(0.0, tr.duration, 1.0 / rate_hz)
    ref = np.array([tr.sample(k) for k in t])
    return t, ref[:, 0], ref[:, 1], ref[:, 2]


def local_search(x, y, x_d, y_d, start=0, window=20):
    """A search along the path from the previous answer (what a pure local method does)."""
    out, k = np.empty(len(x), dtype=int), start
    for j in range(len(x)):
        lo, hi = max(0, k - window), min(len(x_d), k + window + 1)
        k = lo + int(np.argmin(np.hypot(x[j] - x_d[lo:hi], y[j] - y_d[lo:hi])))
        out[j] = k
    return out


def test_at_the_figure8_crossing_the_other_branch_is_nearest():
    t, xd, yd, pd = figure8()
    # the robot runs 5 cm left of the path; at the centre it crosses the other branch
    x, y = xd - 0.05 * np.sin(pd), yd + 0.05 * np.cos(pd)
    mid = len(t) // 2
    sel = slice(mid - 400, mid + 400)  # the second pass through the centre
    xt, _ = metrics.path_errors(x, y, xd, yd, pd)
    want = kd_tree_cross_track(x, y, xd, yd)
    assert np.array_equal(xt, want)
    xt, want = xt[sel], want[sel]
    assert xt.min() < 0.002  # on the other branch, as the definition says
    # a search along the path stays on its branch: 5 cm, wrong at the crossing
    i = local_search(x[sel], y[sel], xd, yd, start=mid - 400)
    seg_local = segment_distance(xd, yd, i, x[sel], y[sel])
    assert seg_local.min() > 0.045
    assert np.abs(seg_local - want).max() > 0.04


def test_equal_to_the_k_d_tree_bit_for_bit():
    rng = np.random.default_rng(7)
    t, xd, yd, pd = figure8()
    for case in range(12):
        scale = 10.0 ** rng.uniform(-3.5, 0.5)
        x = xd + rng.normal(0.0, scale, len(t)) + 0.3 * (case % 4 == 3)
        y = yd + rng.normal(0.0, scale, len(t))
        xr, yr = xd.copy(), yd.copy()
        if case % 3 == 0:  # a reference that holds still: duplicate samples, ties
            k = int(rng.integers(0, len(t) - 500))
            xr[k:k + 300], yr[k:k + 300] = xr[k], yr[k]
            x[k:k + 300:7], y[k:k + 300:7] = xr[k], yr[k]
        if case % 3 == 1:  # coarse coordinates: many equidistant samples
            x, y, xr, yr = (np.round(v, 2) for v in (x, y, xr, yr))
        if case == 5:  # samples the reference lost
            xr[rng.integers(0, len(t), 40)] = np.nan
        if case == 8:  # far from the origin (projected coordinates)
            x, y, xr, yr = x + 4.1e5, y + 5.3e6, xr + 4.1e5, yr + 5.3e6
        xt, _ = metrics.path_errors(x, y, xr, yr, pd)
        assert np.array_equal(xt, kd_tree_cross_track(x, y, xr, yr)), case


def test_ties_and_far_points_are_left_to_the_k_d_tree():
    t, xd, yd, _ = figure8()
    x = np.array([xd[10], xd[10] + 80.0, (xd[20] + xd[21]) / 2])
    y = np.array([yd[10], yd[10] + 60.0, (yd[20] + yd[21]) / 2])
    xr = np.concatenate([xd[:11], xd[10:]])  # sample 10 twice
    yr = np.concatenate([yd[:11], yd[10:]])
    _, flag = nearest.nearest_vertex(xr, yr, x, y)
    # a duplicate sample; a point 100 m off the path (the grid would scan every sample)
    assert flag[0] and flag[1]
    i = metrics.nearest_sample(xr, yr, x, y)
    assert np.array_equal(i, cKDTree(np.stack([xr, yr], 1)).query(np.stack([x, y], 1))[1])
    xt = segment_distance(xr, yr, i, x, y)
    assert np.array_equal(xt, kd_tree_cross_track(x, y, xr, yr))


def test_a_non_finite_state_is_an_infinite_error_not_a_crash():
    t, xd, yd, pd = figure8(50.0)
    x, y = xd + 0.01, yd.copy()
    x[5], y[9] = np.nan, np.inf
    xt, _ = metrics.path_errors(x, y, xd, yd, pd)
    assert np.isinf(xt[5]) and np.isinf(xt[9])
    ok = np.isfinite(xt)
    assert ok.sum() == len(t) - 2 and xt[ok].max() < 0.011
