"""The nearest vertex of a polyline for every query point, compiled (for the cross-track
error of ``tmrctl.firmware.metrics.path_errors``, which owns the metric).

A uniform grid over the vertices (a counting sort by cell, O(n)) and, per query point, a
scan of every vertex in the cells that a square of half-width R around the point
touches, R being the distance to the nearest of a few candidates: the previous point's
answer and its neighbours, and the caller's guess (the reference sample of the same
tick). Any vertex bounds the nearest distance from above, and the robot moves little
from one tick to the next, so R is tight. Every vertex nearer than R lies in those
cells, so the answer is the exact nearest vertex wherever the path runs, its crossings
included (a local search along the path would keep to the branch it is on).

Where the answer would depend on how a tie is broken (a second vertex within a relative
``TIE`` of the nearest squared distance: duplicate vertices, a point exactly between
two) or the square holds more than ``MAX_SCAN`` vertices or spans more than ``MAX_CELLS``
rows of cells (a point far from the path), the point is flagged and the caller asks a
k-d tree: so the index is always the one the k-d tree gives, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TIE = 1e-9  # relative, on squared distances: far beyond any rounding difference
MAX_CELLS = 64  # rows of cells, and vertices, scanned for one point at most: beyond,
MAX_SCAN = 2048  # the point (far from the path, or in a crowded cell) is the k-d tree's
CELL_SPACINGS = 16.0  # grid cell = this many mean vertex spacings
GRID_PER_VERTEX = 16  # cells in the grid at most, per vertex (the cell grows to fit)
HINT = 1  # the previous answer's neighbours on either side that bound R


def _jit(fn):  # noqa: ANN001, ANN202 - a decorator
    """Compiled, and cached on disk where numba can (a read-only install with no cache
    folder: compiled in the process only)."""
    try:
        return njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return njit(cache=False, nogil=True, error_model="numpy")(fn)


@_jit
def _grid(px: np.ndarray, py: np.ndarray, spacings: float, max_grid: int
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, float,
                     int, int]:
    """The vertices sorted by grid cell (counting sort): their coordinates and indices,
    each cell's first entry, and the grid (origin, 1 / cell size, cells in x and y). The
    cell is ``spacings`` mean vertex spacings (it only sets the speed, not the answer)."""
    n = len(px)
    x0, x1, y0, y1 = px[0], px[0], py[0], py[0]
    length = 0.0
    steps = 0
    for j in range(n):
        x0, x1 = min(x0, px[j]), max(x1, px[j])
        y0, y1 = min(y0, py[j]), max(y1, py[j])
        if j:
            d = math.hypot(px[j] - px[j - 1], py[j] - py[j - 1])
            if d > 0:
                length += d
                steps += 1
    span = max(x1 - x0, y1 - y0, 1e-9)
    h = spacings * length / steps if steps else span
    h = max(h, span * 1e-6, math.sqrt((x1 - x0 + span * 1e-3) * (y1 - y0 + span * 1e-3)
                                      / max_grid))
    inv_h = 1.0 / h
    # cells of the vertices: the same arithmetic as the query's, floor((v - v0) * inv_h)
    nx = int(math.floor((x1 - x0) * inv_h)) + 1
    ny = int(math.floor((y1 - y0) * inv_h)) + 1
    cell = np.empty(n, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for j in range(n):
        cx = min(int(math.floor((px[j] - x0) * inv_h)), nx - 1)
        cy = min(int(math.floor((py[j] - y0) * inv_h)), ny - 1)
        cell[j] = cy * nx + cx
        start[cell[j] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    sx = np.empty(n)
    sy = np.empty(n)
    sidx = np.empty(n, dtype=np.int64)
    for j in range(n):
        s = fill[cell[j]]
        fill[cell[j]] = s + 1
        sx[s], sy[s], sidx[s] = px[j], py[j], j
    return sx, sy, sidx, start, x0, y0, inv_h, nx, ny


@_jit
def _query(sx: np.ndarray, sy: np.ndarray, sidx: np.ndarray, start: np.ndarray,
           px: np.ndarray, py: np.ndarray, x0: float, y0: float, inv_h: float, nx: int,
           ny: int, qx: np.ndarray, qy: np.ndarray, guess: np.ndarray, out: np.ndarray,
           flag: np.ndarray) -> int:
    n = len(px)
    m = len(qx)
    hint = 0
    flagged = 0
    for k in range(m):
        x, y = qx[k], qy[k]
        if not (math.isfinite(x) and math.isfinite(y)):
            out[k] = 0
            flag[k] = False  # the caller marks non-finite points itself
            continue
        # R^2: the nearest of the previous answer's neighbours and the caller's guess
        g = guess[k]
        r2 = math.inf
        if 0 <= g < n:
            dx = x - px[g]
            dy = y - py[g]
            r2 = dx * dx + dy * dy
        for j in range(max(0, hint - HINT), min(n, hint + HINT + 1)):
            dx = x - px[j]
            dy = y - py[j]
            d2 = dx * dx + dy * dy
            if d2 < r2:
                r2 = d2
        # widened past every rounding of the cell arithmetic below
        r = (math.sqrt(r2 * (1.0 + 4.0 * TIE)) * (1.0 + 1e-9)
             + 1e-12 * (1.0 + abs(x) + abs(y) + abs(x0) + abs(y0)))
        fx0 = math.floor((x - r - x0) * inv_h)
        fx1 = math.floor((x + r - x0) * inv_h)
        fy0 = math.floor((y - r - y0) * inv_h)
        fy1 = math.floor((y + r - y0) * inv_h)
        cx0 = int(max(0.0, fx0))
        cx1 = int(min(nx - 1.0, fx1))
        cy0 = int(max(0.0, fy0))
        cy1 = int(min(ny - 1.0, fy1))
        # a row's cells [cx0, cx1] are one run of the sorted vertices
        scan = 0
        if cx1 >= cx0:
            for cy in range(cy0, cy1 + 1):
                scan += start[cy * nx + cx1 + 1] - start[cy * nx + cx0]
        if (cy1 - cy0 + 1) > MAX_CELLS or scan > MAX_SCAN:
            out[k] = hint
            flag[k] = True
            flagged += 1
            continue
        best = math.inf
        second = math.inf
        bi = -1
        if cx1 >= cx0:
            for cy in range(cy0, cy1 + 1):
                for s in range(start[cy * nx + cx0], start[cy * nx + cx1 + 1]):
                    dx = x - sx[s]
                    dy = y - sy[s]
                    d2 = dx * dx + dy * dy
                    if d2 < best:
                        second = best
                        best = d2
                        bi = sidx[s]
                    elif d2 < second:
                        second = d2
        if bi < 0 or second <= best * (1.0 + TIE):
            out[k] = hint
            flag[k] = True
            flagged += 1
            continue
        out[k] = bi
        flag[k] = False
        hint = bi
    return flagged


def nearest_vertex(px: np.ndarray, py: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                   guess: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For each query point (qx, qy), the index of the nearest vertex (px, py) (finite
    vertices, at least one), and a flag where the caller must ask a k-d tree instead (a
    tie within ``TIE``, or a point too far from the path for the grid); non-finite points
    get index 0, unflagged. ``guess`` (per point; by default its own index, the
    reference point of the same tick) is a vertex likely near it: it only makes the
    search smaller, and may be out of range."""
    px = np.ascontiguousarray(px, dtype=float)
    py = np.ascontiguousarray(py, dtype=float)
    qx = np.ascontiguousarray(qx, dtype=float)
    qy = np.ascontiguousarray(qy, dtype=float)
    sx, sy, sidx, start, x0, y0, inv_h, nx, ny = _grid(px, py, CELL_SPACINGS,
                                                     GRID_PER_VERTEX * len(px) + 4096)
    if guess is None:
        guess = np.arange(len(qx), dtype=np.int64)
    guess = np.ascontiguousarray(guess, dtype=np.int64)
    out = np.empty(len(qx), dtype=np.int64)
    flag = np.empty(len(qx), dtype=np.bool_)
    _query(sx, sy, sidx, start, px, py, x0, y0, inv_h, nx, ny, qx, qy, guess, out, flag)
    return out, flag



def _example_args() -> tuple[tuple[object, ...], tuple[object, ...]]:
    f, i, b = np.zeros(2), np.zeros(2, dtype=np.int64), np.zeros(2, dtype=np.bool_)
    return ((f, f, CELL_SPACINGS, 4096),
            (f, f, i, i, f, f, 0.0, 0.0, 1.0, 1, 1, f, f, i, i, b))


def _ready(fn: object, args: tuple[object, ...]) -> bool:
    sig = tuple(fn.typeof_pyval(a) for a in args)  # type: ignore[attr-defined]
    if sig in fn.overloads:  # type: ignore[attr-defined]
        return True
    try:  # numba's cache internals (as of 0.68): any change reads as "not cached"
        cache = fn._cache  # type: ignore[attr-defined]
        key = cache._index_key(sig, fn.targetctx.codegen())  # type: ignore[attr-defined]
        return key in cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 - then the caller takes the k-d tree
        return False


def ready() -> bool:
    """Whether the search runs without compiling first: compiled in this process or in
    numba's cache on disk (a first compilation takes seconds, which a single run should
    not wait for: the caller takes the k-d tree, with the same answer)."""
    g, q = _example_args()
    return _ready(_grid, g) and _ready(_query, q)


def compile_now() -> None:
    """Compile (or load) the search, into numba's cache where it can (campaign workers,
    whose runs are many, call this)."""
    g, q = _example_args()
    _grid.compile(tuple(_grid.typeof_pyval(a) for a in g))
    _query.compile(tuple(_query.typeof_pyval(a) for a in q))
