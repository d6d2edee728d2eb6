"""The compiled A* kernel and line-of-sight test (numba): the same search as `astar._search_py`, move for move.

Imported only by `astar.compiled()`, so `import companion` never pays numba's import or a compile. Every
function is compiled on its first call and cached on disk in the folder `astar.numba_cache_dir()` chose before
(the user's NUMBA_CACHE_DIR, else ~/.cache/companion/numba), never beside this file: a cache written into
site-packages outlives the package's files and breaks a later install (issue 22.1). No folder: no cache.

State lives in arrays the caller keeps between calls (`astar._Compiled`), sized to the largest window seen.
A cell's entries are valid only when its stamp is this call's generation (2 * gen open, 2 * gen + 1 closed),
so a call clears nothing: its cost grows with the cells it touches, not with the window.

G is kept as two integer counts, straight moves `a` and diagonal moves `b` (G = a + b sqrt 2): sums of 1s and
sqrt 2s in floating point depend on the order they were added in, so equal paths would get F values an ulp
apart and the tie-break on F would be decided by rounding. From the counts, equal G means equal floats.
"""

from __future__ import annotations

import math

import numpy as np
from numba import config, njit

SQRT2 = math.sqrt(2.0)
# the eight moves in the order the pure kernel tries them: four straight, then four diagonal
DI = np.array([1, -1, 0, 0, 1, 1, -1, -1], dtype=np.int64)
DJ = np.array([0, 0, 1, -1, 1, -1, 1, -1], dtype=np.int64)
# astar.compiled() sets the folder first; without one (unwritable, or this module imported on its own) numba's
# fallback would be this file's __pycache__, inside the installed package: compile on each run instead
CACHE = bool(config.CACHE_DIR)


@njit(cache=CACHE, nogil=True)
def _grown(a, size):
    """`a` with room for twice as many entries, and at least 8 more than its first `size`."""
    out = np.empty(max(2 * a.shape[0], size + 8), dtype=a.dtype)
    out[:size] = a[:size]
    return out


@njit(cache=CACHE, nogil=True)
def search(occ, si, sj, gi, gj, i0, j0, i1, j1, use_h, mark, mark_i0, mark_j0, do_mark, gen, state, hf, hh, hc, hn):
    """A* from (si, sj) to (gi, gj) inside the window, on `occ` in place (global cell indices).

    `state[n]` = (stamp, straight moves, diagonal moves, move that reached it) of window cell n, one cache line
    for what a relaxation reads. The open list is a binary heap in four arrays (F, H, order, cell) with stale
    entries, as heapq in the pure kernel: a cell pushed again with a smaller G pops before its old entry,
    which is then skipped as closed; so both pop in the same order.
    Returns (found, expanded, goal's straight count, goal's diagonal count, hf, hh, hc, hn): the heap arrays,
    grown when they filled up; the path is in `state[:, 3]`.
    """
    h = j1 - j0
    w = i1 - i0
    open_tag = 2 * gen
    closed_tag = open_tag + 1
    lgi, lgj = gi - i0, gj - j0
    s = (si - i0) * h + (sj - j0)
    goal = lgi * h + lgj
    state[s, 0] = open_tag
    state[s, 1] = 0
    state[s, 2] = 0
    state[s, 3] = -1
    dx, dy = abs(si - gi), abs(sj - gj)
    ha, hb = (max(dx, dy) - min(dx, dy), min(dx, dy)) if use_h else (0, 0)
    hf[0] = ha + hb * SQRT2
    hh[0] = hf[0]
    hc[0] = 0
    hn[0] = s
    size = 1
    counter = 0
    expanded = 0
    while size > 0:
        # pop: take the first entry, sink the last one from the top
        cur = hn[0]
        size -= 1
        f, hv, c, nn = hf[size], hh[size], hc[size], hn[size]
        k = 0
        while True:
            m = 2 * k + 1
            if m >= size:
                break
            if m + 1 < size and (hf[m + 1] < hf[m] or (hf[m + 1] == hf[m] and (
                    hh[m + 1] < hh[m] or (hh[m + 1] == hh[m] and hc[m + 1] < hc[m])))):
                m += 1
            if not (hf[m] < f or (hf[m] == f and (hh[m] < hv or (hh[m] == hv and hc[m] < c)))):
                break
            hf[k], hh[k], hc[k], hn[k] = hf[m], hh[m], hc[m], hn[m]
            k = m
        hf[k], hh[k], hc[k], hn[k] = f, hv, c, nn
        if state[cur, 0] == closed_tag:
            continue  # a stale entry: this cell was already closed with a smaller G
        state[cur, 0] = closed_tag
        expanded += 1
        ci = cur // h
        cj = cur - ci * h
        if do_mark:
            mark[ci + i0 - mark_i0, cj + j0 - mark_j0] = True
        if cur == goal:
            return True, expanded, state[cur, 1], state[cur, 2], hf, hh, hc, hn
        if size + 8 > hf.shape[0]:  # room for every neighbour before relaxing them
            hf, hh, hc, hn = _grown(hf, size), _grown(hh, size), _grown(hc, size), _grown(hn, size)
        a, b = state[cur, 1], state[cur, 2]
        for k in range(8):
            ni = ci + DI[k]
            nj = cj + DJ[k]
            if ni < 0 or ni >= w or nj < 0 or nj >= h:
                continue
            n = ni * h + nj
            st = state[n, 0]
            if occ[ni + i0, nj + j0] or st == closed_tag:
                continue
            if k >= 4 and (occ[ci + i0, nj + j0] or occ[ni + i0, cj + j0]):
                continue  # no corner cutting
            na = a + 1 if k < 4 else a
            nb = b + 1 if k >= 4 else b
            if st == open_tag and not (na + nb * SQRT2 < state[n, 1] + state[n, 2] * SQRT2):
                continue
            state[n, 0] = open_tag
            state[n, 1] = na
            state[n, 2] = nb
            state[n, 3] = k
            counter += 1
            if use_h:
                dx, dy = abs(ni - lgi), abs(nj - lgj)
                ha, hb = max(dx, dy) - min(dx, dy), min(dx, dy)
            f = (na + ha) + (nb + hb) * SQRT2
            hv = ha + hb * SQRT2
            # push: move the hole up past every parent that comes after the new entry
            p = size
            while p > 0:
                q = (p - 1) >> 1
                if not (f < hf[q] or (f == hf[q] and (hv < hh[q] or (hv == hh[q] and counter < hc[q])))):
                    break
                hf[p], hh[p], hc[p], hn[p] = hf[q], hh[q], hc[q], hn[q]
                p = q
            hf[p], hh[p], hc[p], hn[p] = f, hv, counter, n
            size += 1
    return False, expanded, 0, 0, hf, hh, hc, hn


@njit(cache=CACHE, nogil=True)
def walk_back(state, goal, h, i0, j0):
    """The path from the start to `goal` as global cells, shape (n, 2)."""
    n = 1
    cur = goal
    while state[cur, 3] >= 0:
        k = state[cur, 3]
        cur -= DI[k] * h + DJ[k]
        n += 1
    out = np.empty((n, 2), dtype=np.int64)
    cur = goal
    for m in range(n - 1, -1, -1):
        ci = cur // h
        out[m, 0] = ci + i0
        out[m, 1] = cur - ci * h + j0
        if m:
            k = state[cur, 3]
            cur -= DI[k] * h + DJ[k]
    return out


@njit(cache=CACHE, nogil=True)
def _clamp(v, n):
    return min(max(v, 0), n - 1)


@njit(cache=CACHE, nogil=True)
def segment_free(occ, i0, j0, nx, ny, ox, oy, c, ax, ay, bx, by):
    """`OccupancyGrid.segment_free`, the same float operations in the same order (see world/geometry/grid.py):
    every cell of the grid traversal, both side cells where it passes a corner, and both rows (columns)
    for a segment along a cell line; a segment with an end outside the grid is not free.

    `occ` is a window of the (tiled) grid, its cell (0, 0) the grid's (i0, j0); the grid is nx x ny cells
    from (ox, oy). The window must hold every cell of the segments' boxes and one ring round them."""
    xmax, ymax = ox + nx * c, oy + ny * c
    if not (ox <= ax < xmax and oy <= ay < ymax and ox <= bx < xmax and oy <= by < ymax):
        return False
    x0, y0 = (ax - ox) / c, (ay - oy) / c
    x1, y1 = (bx - ox) / c, (by - oy) / c
    i, j = _clamp(int(math.floor(x0)), nx), _clamp(int(math.floor(y0)), ny)
    ie, je = _clamp(int(math.floor(x1)), nx), _clamp(int(math.floor(y1)), ny)
    ia, ja = i, j
    # the traversal stays in the box of the end cells, as grid.cells_on_segment's does (the window holds it)
    ilo, ihi, jlo, jhi = min(ia, ie), max(ia, ie), min(ja, je), max(ja, je)
    dx, dy = x1 - x0, y1 - y0
    si = 1 if dx > 0 else -1
    sj = 1 if dy > 0 else -1
    t_dx = abs(1.0 / dx) if dx != 0.0 else math.inf
    t_dy = abs(1.0 / dy) if dy != 0.0 else math.inf
    t_x = ((i + (1 if si > 0 else 0)) - x0) / dx if dx != 0.0 else math.inf
    t_y = ((j + (1 if sj > 0 else 0)) - y0) / dy if dy != 0.0 else math.inf
    along_x = abs(dy) < 1e-9 and ja != je  # the extra rows and columns of a segment along a cell line
    along_y = abs(dx) < 1e-9 and ia != ie
    steps = abs(ie - i) + abs(je - j)
    # the traversal's cells, kept for the cell-line rule; a corner adds two side cells to a step
    ci = np.empty(3 * steps + 1, dtype=np.int64)
    cj = np.empty(3 * steps + 1, dtype=np.int64)
    ci[0], cj[0] = i, j
    n = 1
    for _ in range(steps):
        if abs(t_x - t_y) < 1e-12:
            ci[n], cj[n] = min(max(i + si, ilo), ihi), min(max(j, jlo), jhi)
            ci[n + 1], cj[n + 1] = min(max(i, ilo), ihi), min(max(j + sj, jlo), jhi)
            n += 2
            i, j, t_x, t_y = i + si, j + sj, t_x + t_dx, t_y + t_dy
        elif t_x < t_y:
            i, t_x = i + si, t_x + t_dx
        else:
            j, t_y = j + sj, t_y + t_dy
        ci[n], cj[n] = min(max(i, ilo), ihi), min(max(j, jlo), jhi)
        n += 1
        if i == ie and j == je:
            break
    for k in range(n):
        if occ[ci[k] - i0, cj[k] - j0]:
            return False
        if along_x and (occ[ci[k] - i0, ja - j0] or occ[ci[k] - i0, je - j0]):
            return False
        if along_y and (occ[ia - i0, cj[k] - j0] or occ[ie - i0, cj[k] - j0]):
            return False
    if along_x and along_y:  # the rows added first are crossed with the columns too
        for jj in (ja, je):
            if occ[ia - i0, jj - j0] or occ[ie - i0, jj - j0]:
                return False
    return True


@njit(cache=CACHE, nogil=True)
def shortcut(occ, i0, j0, nx, ny, ox, oy, c, xs, ys):
    """`planner.path.shortcut` in one call: indices of the points kept (from each anchor, skip ahead while the
    straight segment from it stays free)."""
    m = len(xs)
    keep = np.empty(m, dtype=np.int64)
    keep[0] = 0
    n = 1
    anchor = 0
    k = 1
    while k < m:
        if k + 1 < m and segment_free(occ, i0, j0, nx, ny, ox, oy, c, xs[anchor], ys[anchor], xs[k + 1], ys[k + 1]):
            k += 1
            continue
        keep[n] = k
        n += 1
        anchor = k
        k += 1
    return keep[:n]
