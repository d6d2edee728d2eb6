"""The MovingAI grid benchmark formats (https://movingai.com/benchmarks/formats.html), parsed from text.

A `.map` file is a header (`type octile`, `height H`, `width W`, `map`) and H rows of W characters; `.`, `G` and
`S` are passable, everything else (`@`, `O`, `T`, `W`) is not. A `.scen` file (`version 1`) holds one problem a
line: bucket, map, width, height, start x, start y, goal x, goal y, optimal length. The lengths are those of
our search: 8-connected, diagonals sqrt 2, no corner cutting; summed in single precision and printed to six
significant digits, so a true optimum lies within one unit of the last printed digit (374.76450 is printed
374.764 in 8room_000.map.scen: the float32 sum was a hair below the half).

Cells here are (row, column) = (y, x), so a grid is indexed `occupied[y, x]` as the file draws it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PASSABLE = frozenset(".GS")


@dataclass(frozen=True)
class Scenario:
    bucket: int
    map_name: str
    start: tuple[int, int]  # (row, column)
    goal: tuple[int, int]
    optimal_length: float
    printed_decimals: int  # how many decimals the file gave

    @property
    def tolerance(self) -> float:
        """How far a true optimum may lie from the printed length: one unit of its last digit."""
        return 10.0 ** -self.printed_decimals


def parse_map(text: str) -> np.ndarray:
    """The grid of a `.map` file: a bool array [row, column], True where the cell is blocked."""
    lines = text.splitlines()
    header = {}
    k = 0
    while lines[k].strip() != "map":
        key, _, value = lines[k].partition(" ")
        header[key] = value.strip()
        k += 1
    height, width = int(header["height"]), int(header["width"])
    rows = lines[k + 1:k + 1 + height]
    if len(rows) != height or any(len(r) < width for r in rows):
        raise ValueError(f"a {height} x {width} map needs {height} rows of {width} cells")
    grid = np.frombuffer("".join(r[:width] for r in rows).encode("ascii"), dtype=np.uint8).reshape(height, width)
    passable = np.zeros(256, dtype=bool)
    passable[[ord(c) for c in PASSABLE]] = True
    return ~passable[grid]


def parse_scenarios(text: str) -> list[Scenario]:
    """The problems of a `.scen` file (version 1), in file order."""
    out = []
    for line in text.splitlines()[1:]:
        fields = line.split()
        if not fields:
            continue
        bucket, name, _w, _h, sx, sy, gx, gy, length = fields
        decimals = len(length.partition(".")[2])
        out.append(Scenario(int(bucket), name.rsplit("/", 1)[-1], (int(sy), int(sx)), (int(gy), int(gx)),
                            float(length), decimals))
    return out
