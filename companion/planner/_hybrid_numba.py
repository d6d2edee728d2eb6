"""The compiled kernels of the hybrid's step (numba): the APF's repulsion over the sensed cells within d0 and
the see-through test of a forgetting memory, the same float operations in the same order as their numpy
references (`apf.repulsion` over `ObstacleMemory.obstacle_points`, and `ObstacleMemory._see_through`).

Imported only by `hybrid_kernels.hybrid_kernel()`, after `astar.numba_cache_dir()` chose the cache folder (as
`_astar_numba.py` is): never beside this file. Each numpy call on a few dozen points costs a microsecond or
two of dispatch; the step made a few dozen of them, these loops make one call each.
"""

from __future__ import annotations

import math

import numpy as np
from numba import config, njit

from companion.planner._astar_numba import segment_free

CACHE = bool(config.CACHE_DIR)  # no folder chosen: compile on each run rather than cache into the package


@njit(cache=CACHE, nogil=True)
def repulsion(block, i0, j0, ox, oy, c, px, py, radius, gain, d0):
    """The repulsive force at (px, py) of the occupied cells of `block` (a window of the hits grid, its cell
    (0, 0) the grid's (i0, j0), the grid from (ox, oy)) whose centre lies within `radius` of it: the cells in
    the row-major order `obstacle_points` lists them, each term added in turn as numpy's sum over them does."""
    fx, fy = 0.0, 0.0
    ni, nj = block.shape
    for a in range(ni):
        x = ox + (float(i0 + a) + 0.5) * c
        for b in range(nj):
            if not block[a, b]:
                continue
            y = oy + (float(j0 + b) + 0.5) * c
            if not np.hypot(x - px, y - py) < radius:
                continue
            ax, ay = px - x, py - y
            r = np.hypot(ax, ay)
            if r < d0 and r > 1e-9:
                s = (gain * (1.0 / r - 1.0 / d0) / (r * r)) / r
                fx += s * ax
                fy += s * ay
    return fx, fy


@njit(cache=CACHE, nogil=True)
def see_through(dx, dy, bearing, ranges, base, inc, sectors_round, max_m, min_m, c, tan_third):
    """Which sensed cells (offsets dx, dy from the vehicle, `bearing` their np.arctan2(dy, dx): numpy's atan2
    differs from libm's in the last bit) the scan sees through: the nearest sector's centre ray is free past
    them by a cell, they lie beyond the min range and inside the sector's span of rays."""
    nr = len(ranges)
    out = np.zeros(len(dx), dtype=np.bool_)
    for m in range(len(dx)):
        k = int(np.rint((bearing[m] - base) / inc)) % sectors_round
        if k >= nr:
            continue  # past the scan's last sector: no reading
        r = ranges[k]
        if math.isnan(r):
            continue
        free_to = (max_m if math.isinf(r) else min(r, max_m)) - c
        theta = base + inc * float(k)
        cs, sn = math.cos(theta), math.sin(theta)
        along = dx[m] * cs + dy[m] * sn
        across = abs(dy[m] * cs - dx[m] * sn)
        out[m] = (along <= free_to and dx[m] * dx[m] + dy[m] * dy[m] >= min_m * min_m
                  and (across <= c / 2.0 or across <= along * tan_third))
    return out


@njit(cache=CACHE, nogil=True)
def stamp_discs(block, i0, j0, nx, ny, ox, oy, c, pts, radius):
    """`OccupancyGrid.stamp_discs(pts, radius)` into `block`, a dense copy of the grid's window from cell
    (i0, j0) that holds every point's disc: each point's window of cells as `window_around` clamps it, a cell
    marked when its centre is within radius of the point."""
    for m in range(pts.shape[0]):
        px, py = pts[m, 0], pts[m, 1]
        a0 = min(max(int(math.floor((px - radius - ox) / c)), 0), nx - 1)
        b0 = min(max(int(math.floor((py - radius - oy) / c)), 0), ny - 1)
        a1 = min(max(int(math.floor((px + radius - ox) / c)), 0), nx - 1) + 1
        b1 = min(max(int(math.floor((py + radius - oy) / c)), 0), ny - 1) + 1
        for i in range(a0, a1):
            x = ox + (float(i) + 0.5) * c
            for j in range(b0, b1):
                if np.hypot(x - px, oy + (float(j) + 0.5) * c - py) <= radius:
                    block[i - i0, j - j0] = True
    return block


@njit(cache=CACHE, nogil=True)
def discs_within(i0, j0, i1, j1, ox, oy, c, pts, radius):
    """`OccupancyGrid.stamp_discs(pts, radius, within=w)`'s mask over the window w: a cell marked when its
    centre is within radius of any of the points."""
    out = np.zeros((i1 - i0, j1 - j0), dtype=np.bool_)
    for i in range(i0, i1):
        x = ox + (float(i) + 0.5) * c
        for j in range(j0, j1):
            y = oy + (float(j) + 0.5) * c
            for m in range(pts.shape[0]):
                if np.hypot(x - pts[m, 0], y - pts[m, 1]) <= radius:
                    out[i - i0, j - j0] = True
                    break
    return out


@njit(cache=CACHE, nogil=True)
def polyline_free(occ, i0, j0, nx, ny, ox, oy, c, xs, ys):
    """Is every segment of the polyline free (`_astar_numba.segment_free`, `occ` the window from (i0, j0) of
    the points' box of cells and a ring round it)?"""
    for k in range(len(xs) - 1):
        if not segment_free(occ, i0, j0, nx, ny, ox, oy, c, xs[k], ys[k], xs[k + 1], ys[k + 1]):
            return False
    return True


@njit(cache=CACHE, nogil=True)
def see_through_apply(stack, part, li, lj, offsets, dx, dy, bearing, ranges, base, inc, sectors_round, max_m,
                      min_m, c, tan_third, points, x0, y0, nx, ny, miss):
    """`ObstacleMemory._see_through` after it gathered the sensed cells round the vehicle: MISS for each one the
    scan sees through (`see_through`) and no return of this scan lies in, 0 at least. `stack[k]` is the evidence
    tile of part k, its cell (0, 0) the grid's offsets[k]; point m is cell (li, lj) of tile part[m]. Returns the
    cells that reached 0 (grid i and j, in the order the reference lists them) and which parts changed."""
    missed = see_through(dx, dy, bearing, ranges, base, inc, sectors_round, max_m, min_m, c, tan_third)
    ns = points.shape[0]
    si = np.empty(ns, dtype=np.int64)
    sj = np.empty(ns, dtype=np.int64)
    n_seen = 0
    for m in range(ns):  # the cells of this scan's returns: seen, not seen through
        i = int(math.floor((points[m, 0] - x0) / c))
        j = int(math.floor((points[m, 1] - y0) / c))
        if 0 <= i < nx and 0 <= j < ny:
            si[n_seen], sj[n_seen] = i, j
            n_seen += 1
    gone_i = np.empty(len(li), dtype=np.int64)
    gone_j = np.empty(len(li), dtype=np.int64)
    touched = np.zeros(stack.shape[0], dtype=np.bool_)
    n_gone = 0
    for m in range(len(li)):
        if not missed[m]:
            continue
        k = part[m]
        gi, gj = li[m] + offsets[k, 0], lj[m] + offsets[k, 1]
        seen = False
        for s in range(n_seen):
            if si[s] == gi and sj[s] == gj:
                seen = True
                break
        if seen:
            continue
        v = stack[k, li[m], lj[m]] - miss
        touched[k] = True
        if v <= 0:
            v = 0
            gone_i[n_gone], gone_j[n_gone] = gi, gj
            n_gone += 1
        stack[k, li[m], lj[m]] = v
    return gone_i[:n_gone], gone_j[:n_gone], touched


@njit(cache=CACHE, nogil=True)
def mark_returns(hs, es, pts, x0, y0, c, nx, ny, ti0, tj0, n, hit, max_evidence, forget):
    """`OccupancyGrid.mark_points` then `ObstacleMemory._add_evidence` for one scan's returns, on stacked tiles:
    hs[a, b] and es[a, b] are the hits and evidence tiles (ti0 + a, tj0 + b), zeros where none. Returns the
    points that marked a cell, which hits and evidence tiles changed, the tiles a new cell was marked in, and
    each new cell (i, j) with its marking point from the cell's low corner."""
    m = pts.shape[0]
    marks = np.zeros(m, dtype=np.bool_)
    hit_changed = np.zeros(hs.shape[:2], dtype=np.bool_)
    ev_changed = np.zeros(hs.shape[:2], dtype=np.bool_)
    new_in = np.zeros(hs.shape[:2], dtype=np.bool_)
    xmax, ymax = x0 + nx * c, y0 + ny * c
    for k in range(m):  # mark_points: the first point in each free cell marks it
        x, y = pts[k, 0], pts[k, 1]
        if not (x >= x0 and x < xmax and y >= y0 and y < ymax):
            continue
        i = min(max(int(math.floor((x - x0) / c)), 0), nx - 1)
        j = min(max(int(math.floor((y - y0) / c)), 0), ny - 1)
        a, b = i // n - ti0, j // n - tj0
        if not hs[a, b, i % n, j % n]:
            hs[a, b, i % n, j % n] = True
            marks[k] = True
            hit_changed[a, b] = True
    new_i = np.empty(m, dtype=np.int64)
    new_j = np.empty(m, dtype=np.int64)
    off = np.empty((m, 2))
    q = 0
    if not forget:
        return marks, hit_changed, ev_changed, new_in, new_i[:0], new_j[:0], off[:0]
    seen_i = np.empty(m, dtype=np.int64)
    seen_j = np.empty(m, dtype=np.int64)
    n_seen = 0
    for k in range(m):  # _add_evidence: once a cell a scan
        i = int(math.floor((pts[k, 0] - x0) / c))
        j = int(math.floor((pts[k, 1] - y0) / c))
        if not (0 <= i < nx and 0 <= j < ny):
            continue
        dup = False
        for s in range(n_seen):
            if seen_i[s] == i and seen_j[s] == j:
                dup = True
                break
        if dup:
            continue
        seen_i[n_seen], seen_j[n_seen] = i, j
        n_seen += 1
        a, b, li, lj = i // n - ti0, j // n - tj0, i % n, j % n
        if marks[k]:
            new_in[a, b] = True
            es[a, b, li, lj] = hit
            ev_changed[a, b] = True
            new_i[q], new_j[q] = i, j
            off[q, 0], off[q, 1] = pts[k, 0] - x0 - i * c, pts[k, 1] - y0 - j * c
            q += 1
        elif es[a, b, li, lj] > 0:
            es[a, b, li, lj] = min(es[a, b, li, lj] + hit, max_evidence)
            ev_changed[a, b] = True
    return marks, hit_changed, ev_changed, new_in, new_i[:q], new_j[:q], off[:q]
