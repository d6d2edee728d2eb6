"""The compiled jump point search kernel (numba): the same search as `jps._search_py`, move for move.

Imported only by `jps.compiled()`, so `import companion` never pays numba's import or a compile; every function
is compiled on its first call and cached on disk in the folder `astar.numba_cache_dir()` chose, as the A* kernel
is (see `_astar_numba.py`): never beside this file, inside the installed package (issue 22.1).

State lives in arrays the caller keeps between calls (`jps._Compiled`), sized to the largest window seen. A
cell's entries are valid only when its stamp is this call's generation (2 * gen open, 2 * gen + 1 closed), so
a call clears nothing. Only jump points get state; the cells between them are scanned, never stored.
"""

from __future__ import annotations

import math

import numpy as np
from numba import config, njit

SQRT2 = math.sqrt(2.0)
SPLIT = 32  # `jps.SPLIT`: a scan stops after this many steps and its cell becomes a jump point
CACHE = bool(config.CACHE_DIR)  # no folder chosen: compile on each run rather than cache into the package


@njit(cache=CACHE, nogil=True)
def _grown(a, size, room):
    """`a` with room for twice as many entries, and at least `room` more than its first `size`."""
    out = np.empty((max(2 * a.shape[0], size + room), a.shape[1]), dtype=a.dtype)
    out[:size] = a[:size]
    return out


@njit(cache=CACHE, nogil=True)
def _sign(v):
    return (v > 0) - (v < 0)


@njit(cache=CACHE, nogil=True)
def search(occ, si, sj, gi, gj, i0, j0, i1, j1, use_h, mark, mark_i0, mark_j0, do_mark, gen, state, heap):
    """JPS from (si, sj) to (gi, gj) inside the window, on `occ` in place (global cell indices).

    `state[n]` = (stamp, straight moves, diagonal moves, parent jump point) of window cell n (-1: the start).
    The open list is a 4-ary heap of rows (F, H, order, cell), one cache line or two per level, with stale
    entries as heapq in the pure kernel; the keys are unique (order is a count), so both pop in the same order.
    Returns (found, expanded, touched, goal's straight count, goal's diagonal count, heap): the heap grown when
    it filled up; the path is in `state[:, 3]`.
    """
    h = j1 - j0
    s = (si - i0) * h + (sj - j0)
    state[s, 0] = 2 * gen
    state[s, 1] = 0
    state[s, 2] = 0
    state[s, 3] = -1
    dx, dy = abs(si - gi), abs(sj - gj)
    ha, hb = (max(dx, dy) - min(dx, dy), min(dx, dy)) if use_h else (0, 0)
    heap[0, 0] = ha + hb * SQRT2
    heap[0, 1] = heap[0, 0]
    heap[0, 2] = 0
    heap[0, 3] = s
    size, counter, expanded, touched = 1, 0, 0, 0
    while True:
        status, size, counter, expanded, touched, a, b = _expand(
            occ, gi, gj, i0, j0, i1, j1, use_h, mark, mark_i0, mark_j0, do_mark, gen, state, heap,
            size, counter, expanded, touched)
        if status != _NEEDS_ROOM:
            return status == _FOUND, expanded, touched, a, b, heap
        room = 8 + 2 * min(i1 - i0, j1 - j0)
        heap = _grown(heap, size, room)


_NOT_FOUND, _FOUND, _NEEDS_ROOM = 0, 1, 2


@njit(cache=CACHE, nogil=True)
def _expand(occ, gi, gj, i0, j0, i1, j1, use_h, mark, mark_i0, mark_j0, do_mark, gen, state, heap,
            size, counter, expanded, touched):
    """The search loop of `search`, from the open list as it is, until it ends or the heap has no room left for
    one more expansion's successors: (status, size, counter, expanded, touched, goal's straight and diagonal
    counts). Growing the heap is left to the caller so that no array is reassigned inside the loop (numba then
    updates the arrays' reference counts, atomically, at every turn).

    The jumps are written out here rather than called: a call that takes the grid costs two atomic
    reference-count updates, which took more than half the time when the scans were functions of their own.
    `free(x, y)` below stands for `i0 <= x < i1 and j0 <= y < j1 and not occ[x, y]` (outside the window is wall).
    """
    h = j1 - j0
    open_tag = 2 * gen
    closed_tag = open_tag + 1
    goal = (gi - i0) * h + (gj - j0)
    ha, hb = 0, 0
    room = 8 + 2 * min(i1 - i0, j1 - j0)  # the most successors one expansion pushes: 2 per diagonal cell
    mi = np.empty(8, dtype=np.int64)  # this jump point's moves (di, dj)
    mj = np.empty(8, dtype=np.int64)
    all_i = (1, -1, 0, 0, 1, 1, -1, -1)  # from the start: four straight moves, then four diagonal ones
    all_j = (0, 0, 1, -1, 1, -1, 1, -1)
    while size > 0:
        if size + room > heap.shape[0]:  # room for every successor of the next expansion
            return _NEEDS_ROOM, size, counter, expanded, touched, 0, 0
        # pop: take the first entry, sink the last one from the top
        cur = int(heap[0, 3])
        size -= 1
        f, hv, c = heap[size, 0], heap[size, 1], heap[size, 2]
        k = 0
        while True:
            m = 4 * k + 1
            if m >= size:
                break
            for r in range(m + 1, min(m + 4, size)):  # the least of the children
                if heap[r, 0] < heap[m, 0] or (heap[r, 0] == heap[m, 0] and (
                        heap[r, 1] < heap[m, 1] or (heap[r, 1] == heap[m, 1] and heap[r, 2] < heap[m, 2]))):
                    m = r
            if not (heap[m, 0] < f or (heap[m, 0] == f and (heap[m, 1] < hv or (heap[m, 1] == hv and heap[m, 2] < c)))):
                break
            heap[k] = heap[m]
            k = m
        heap[k] = heap[size]
        if state[cur, 0] == closed_tag:
            continue  # a stale entry: this jump point was already closed with a smaller G
        state[cur, 0] = closed_tag
        expanded += 1
        ci = cur // h + i0
        cj = cur - (cur // h) * h + j0
        if do_mark:
            mark[ci - mark_i0, cj - mark_j0] = True
        if cur == goal:
            return _FOUND, size, counter, expanded, touched, state[cur, 1], state[cur, 2]
        # the moves kept at this jump point (`jps._successor_moves`, in its order); it was reached by the last
        # move of the diagonal-first path from its parent
        par = state[cur, 3]
        nm = 0
        if par < 0:
            for q in range(8):
                mi[q], mj[q] = all_i[q], all_j[q]
            nm = 8
        else:
            ddi = ci - (par // h + i0)
            ddj = cj - (par - (par // h) * h + j0)
            di = _sign(ddi) if abs(ddi) >= abs(ddj) else 0
            dj = _sign(ddj) if abs(ddj) >= abs(ddi) else 0
            if di != 0 and dj != 0:
                mi[0], mj[0], mi[1], mj[1], mi[2], mj[2] = di, 0, 0, dj, di, dj
                nm = 3
            else:
                mi[0], mj[0] = di, dj
                nm = 1
                nf = 0
                for s in (1, -1):
                    # the side cell (x, y) and the one behind it (x - di, y - dj)
                    x, y = (ci, cj + s) if di != 0 else (ci + s, cj)
                    if ((i0 <= x < i1 and j0 <= y < j1 and not occ[x, y])
                            and not (i0 <= x - di < i1 and j0 <= y - dj < j1 and not occ[x - di, y - dj])):
                        mi[nm], mj[nm] = x - ci, y - cj
                        mi[4 + nf], mj[4 + nf] = x - ci + di, y - cj + dj
                        nm += 1
                        nf += 1
                for q in range(nf):
                    mi[nm], mj[nm] = mi[4 + q], mj[4 + q]
                    nm += 1
        a, b = state[cur, 1], state[cur, 2]
        for q in range(nm):
            di, dj = mi[q], mj[q]
            diagonal = di != 0 and dj != 0
            # the jump: a straight move is one scan along (di, dj); a diagonal one steps along the diagonal until
            # it is blocked, scanning along (di, 0) and (0, dj) from every cell it reaches, and every jump point
            # those scans find is a successor of this one (the diagonal cells themselves are never pushed)
            i, j = ci, cj
            run = 0
            while True:
                on_goal = False
                if diagonal:
                    if not ((i0 <= i + di < i1 and j0 <= j + dj < j1) and not occ[i + di, j]
                            and not occ[i, j + dj] and not occ[i + di, j + dj]):
                        break  # the next diagonal step would cut a corner or enter a wall
                    i += di
                    j += dj
                    touched += 1
                    run += 1
                    if do_mark:
                        mark[i - mark_i0, j - mark_j0] = True
                    # the goal, or the split of a long run: pushed as a jump point, its scans left to its expansion
                    on_goal = (i == gi and j == gj) or run == SPLIT
                for sub in range(1 if on_goal or not diagonal else 2):
                    found = on_goal
                    x, y = i, j
                    if not on_goal and (sub == 0 if diagonal else di != 0):
                        # a scan along i in column y; the side columns y +- 1 exist or not for the whole scan, and
                        # the cell behind a side cell was beside the scan one step before, so inside the window
                        sdi = di
                        ya, yb = y + 1, y - 1
                        va, vb = ya < j1, yb >= j0
                        steps = 0
                        while True:
                            x += sdi
                            if x < i0 or x >= i1 or occ[x, y]:
                                break
                            touched += 1
                            steps += 1
                            if do_mark:
                                mark[x - mark_i0, y - mark_j0] = True
                            if x == gi and y == gj:
                                found = True
                                break
                            # a forced neighbour: a side cell free and the one behind it blocked
                            if ((va and not occ[x, ya] and occ[x - sdi, ya])
                                    or (vb and not occ[x, yb] and occ[x - sdi, yb]) or steps == SPLIT):
                                found = True
                                break
                    elif not on_goal:
                        sdj = dj  # a scan along j in row x, the same way
                        xa, xb = x + 1, x - 1
                        va, vb = xa < i1, xb >= i0
                        steps = 0
                        while True:
                            y += sdj
                            if y < j0 or y >= j1 or occ[x, y]:
                                break
                            touched += 1
                            steps += 1
                            if do_mark:
                                mark[x - mark_i0, y - mark_j0] = True
                            if x == gi and y == gj:
                                found = True
                                break
                            if ((va and not occ[xa, y] and occ[xa, y - sdj])
                                    or (vb and not occ[xb, y] and occ[xb, y - sdj]) or steps == SPLIT):
                                found = True
                                break
                    if not found:
                        continue
                    # the successor (x, y), reached along the diagonal-first octile path from this jump point
                    n = (x - i0) * h + (y - j0)
                    st = state[n, 0]
                    if st == closed_tag:
                        continue
                    dx, dy = abs(x - ci), abs(y - cj)
                    na, nb = a + max(dx, dy) - min(dx, dy), b + min(dx, dy)
                    if st == open_tag and not (na + nb * SQRT2 < state[n, 1] + state[n, 2] * SQRT2):
                        continue
                    state[n, 0] = open_tag
                    state[n, 1] = na
                    state[n, 2] = nb
                    state[n, 3] = cur
                    counter += 1
                    if use_h:
                        dx, dy = abs(x - gi), abs(y - gj)
                        ha, hb = max(dx, dy) - min(dx, dy), min(dx, dy)
                    f = (na + ha) + (nb + hb) * SQRT2
                    hv = ha + hb * SQRT2
                    # push: move the hole up past every parent that comes after the new entry
                    p = size
                    while p > 0:
                        r = (p - 1) >> 2
                        if not (f < heap[r, 0] or (f == heap[r, 0] and (
                                hv < heap[r, 1] or (hv == heap[r, 1] and counter < heap[r, 2])))):
                            break
                        heap[p] = heap[r]
                        p = r
                    heap[p, 0], heap[p, 1], heap[p, 2], heap[p, 3] = f, hv, counter, n
                    size += 1
                if on_goal or not diagonal:
                    break
    return _NOT_FOUND, size, counter, expanded, touched, 0, 0


@njit(cache=CACHE, nogil=True)
def full_path(state, goal, h, i0, j0):
    """The cell path from the start to `goal` as global cells, shape (n, 2): every cell of the diagonal-first
    octile path between each jump point and its parent (walked back: straight moves first, then diagonal)."""
    n = 1
    cur = goal
    while state[cur, 3] >= 0:
        par = state[cur, 3]
        n += max(abs(cur // h - par // h), abs(cur % h - par % h))
        cur = par
    out = np.empty((n, 2), dtype=np.int64)
    cur = goal
    m = n - 1
    out[m, 0], out[m, 1] = cur // h + i0, cur % h + j0
    while state[cur, 3] >= 0:
        par = state[cur, 3]
        ci, cj, pi, pj = cur // h, cur % h, par // h, par % h
        while ci != pi or cj != pj:
            ddi, ddj = abs(pi - ci), abs(pj - cj)
            if ddi >= ddj:
                ci += _sign(pi - ci)
            if ddj >= ddi:
                cj += _sign(pj - cj)
            m -= 1
            out[m, 0], out[m, 1] = ci + i0, cj + j0
        cur = par
    return out
