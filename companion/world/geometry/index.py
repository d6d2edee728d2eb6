"""A spatial index: which shapes are near a point, without asking every shape."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

from companion.world.geometry.shapes import Shape


class ShapeIndex(Sequence[Shape]):
    """The shapes of a world in a uniform bucket grid over their bounding boxes.

    A range scan, a collision check or a clearance asks only the shapes whose box meets the query's box,
    so its cost grows with what is near, not with the world (a 2 km world of 200 obstacles: a handful
    a scan instead of 200). A uniform grid, not an R-tree: the obstacles of a mission are of one
    scale, a query is a box a sensor range wide, and a bucket lookup is a dict get (shapely's STRtree
    would be a compiled dependency for no better answer). Answers equal asking every shape in turn:
    candidates come back in the shapes' order, so ties go to the same shape as before.

    It is a sequence of its shapes, so anything that takes a list of shapes takes an index.
    """

    def __init__(self, shapes: Iterable[Shape], bucket_m: float | None = None, max_buckets_per_shape: int = 4096):
        self.shapes: tuple[Shape, ...] = tuple(shapes)
        self.boxes = tuple((b[0][0], b[0][1], b[1][0], b[1][1]) for b in (s.bbox for s in self.shapes))
        if bucket_m is None:  # about one obstacle a bucket, never finer than 4 m
            sides = sorted(max(x1 - x0, y1 - y0) for x0, y0, x1, y1 in self.boxes)
            bucket_m = max(sides[len(sides) // 2] if sides else 0.0, 4.0)
        self.bucket_m = float(bucket_m)
        self.buckets: dict[tuple[int, int], list[int]] = {}
        self.big: list[int] = []  # shapes over more buckets than max_buckets_per_shape: asked every time
        for k, (x0, y0, x1, y1) in enumerate(self.boxes):
            bi0, bj0, bi1, bj1 = self._bucket_range(x0, y0, x1, y1)
            if (bi1 - bi0 + 1) * (bj1 - bj0 + 1) > max_buckets_per_shape:
                self.big.append(k)
                continue
            for bi in range(bi0, bi1 + 1):
                for bj in range(bj0, bj1 + 1):
                    self.buckets.setdefault((bi, bj), []).append(k)
        if self.boxes:
            self.extent = (min(b[0] for b in self.boxes), min(b[1] for b in self.boxes),
                           max(b[2] for b in self.boxes), max(b[3] for b in self.boxes))
        else:
            self.extent = (0.0, 0.0, 0.0, 0.0)

    def __len__(self) -> int:
        return len(self.shapes)

    def __getitem__(self, k):  # type: ignore[override]
        return self.shapes[k]

    def __iter__(self):
        return iter(self.shapes)

    def _bucket_range(self, x0: float, y0: float, x1: float, y1: float) -> tuple[int, int, int, int]:
        b = self.bucket_m
        return math.floor(x0 / b), math.floor(y0 / b), math.floor(x1 / b), math.floor(y1 / b)

    def candidates(self, lo: Sequence[float], hi: Sequence[float]) -> list[int]:
        """Indices, in order, of the shapes whose bounding box meets the box lo..hi (edges count)."""
        qx0, qy0, qx1, qy1 = float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
        bi0, bj0, bi1, bj1 = self._bucket_range(qx0, qy0, qx1, qy1)
        if (bi1 - bi0 + 1) * (bj1 - bj0 + 1) > len(self.buckets):  # a query wider than the world: ask all
            found: Iterable[int] = range(len(self.shapes))
        elif bi0 == bi1 and bj0 == bj1 and not self.big:  # the common case: one bucket, already in order
            found = self.buckets.get((bi0, bj0), ())
        else:
            ids = set(self.big)
            for bi in range(bi0, bi1 + 1):
                for bj in range(bj0, bj1 + 1):
                    ids.update(self.buckets.get((bi, bj), ()))
            found = sorted(ids)
        boxes = self.boxes
        return [k for k in found
                if boxes[k][0] <= qx1 and boxes[k][2] >= qx0 and boxes[k][1] <= qy1 and boxes[k][3] >= qy0]

    def near(self, p: Sequence[float], radius_m: float) -> list[Shape]:
        """The shapes, in order, whose bounding box is within radius_m of p on both axes: every shape
        nearer than radius_m is among them."""
        px, py = float(p[0]), float(p[1])
        return [self.shapes[k] for k in self.candidates((px - radius_m, py - radius_m), (px + radius_m, py + radius_m))]

    def nearest(self, p: Sequence[float], where: Callable[[Shape], bool] | None = None) -> tuple[float, Shape | None]:
        """As `nearest()` over every shape (of those `where` accepts): asks boxes of doubling size round p.

        A shape outside a box of half-width r is farther than r, so once the best found is within r it is
        the best of all, and the first of the shapes in order at that distance, as the brute force gives.
        """
        px, py = float(p[0]), float(p[1])
        x0, y0, x1, y1 = self.extent
        reach = max(abs(px - x0), abs(px - x1), abs(py - y0), abs(py - y1))  # a box this wide holds all
        asked: dict[int, float] = {}
        r = self.bucket_m
        while True:
            best, which = math.inf, None
            for k in self.candidates((px - r, py - r), (px + r, py + r)):
                if k not in asked:
                    s = self.shapes[k]
                    asked[k] = s.distance(p) if where is None or where(s) else math.inf
                if asked[k] < best:
                    best, which = asked[k], self.shapes[k]
            if best <= r or r >= reach:
                return best, which
            r *= 2.0


def nearest(shapes: Iterable[Shape], p: Sequence[float]) -> tuple[float, Shape | None]:
    """Signed distance from p to the nearest shape and that shape (inf, None without shapes)."""
    if isinstance(shapes, ShapeIndex):
        return shapes.nearest(p)
    best, which = math.inf, None
    for s in shapes:
        d = s.distance(p)
        if d < best:
            best, which = d, s
    return best, which
