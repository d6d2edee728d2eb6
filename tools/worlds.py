"""Generated missions for scale: kilometre worlds that are not shipped in missions/ (they take seconds to plan).

    python tools/worlds.py 2km --out /tmp/world-2km.json          # 2 km x 2 km, 200 obstacles
    python tools/worlds.py corridor-10km --out /tmp/corridor.json  # 10 km x 10 km bounds, a 10 km corridor
    python tools/worlds.py square --size 1000 --obstacles 50 --out /tmp/w.json

Every world is a mission document (the schema of missions/*.json), made from a seed, so the same
command gives the same world; `companion plan` and `companion fly` take the file as any mission.

- `square`: obstacles scattered over a size x size world (boxes, circles and walls, a fixed share each),
  kept clear of the start, the waypoints and each other's inflated area; the route is a tour through
  the four quadrants from the south-west corner, so the legs are a fraction of the world.
- `2km`: `square` at 2000 m with 200 obstacles (the issue's kilometre world).
- `corridor-10km`: a 10 km x 10 km world and a straight 10 km corridor across it (walls of 200 m
  segments with gaps either side, 40 m apart), with boxes standing in it every 250 m, alternately
  from either wall; 0.5 m cells. Its bounds hold 400 million cells: the planner may only pay for the
  tiles it sensed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.bench.worlds import corridor, square, world_2km  # noqa: E402

WORLDS = {"2km": lambda a: world_2km(a.seed), "corridor-10km": lambda a: corridor(10_000.0, 0.5, a.seed),
          "square": lambda a: square(a.size, a.obstacles, a.seed)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("world", choices=sorted(WORLDS))
    ap.add_argument("--out", type=Path, help="mission file to write (default: stdout)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--size", type=float, default=1000.0, help="square: side of the world, m")
    ap.add_argument("--obstacles", type=int, default=50, help="square: how many obstacles")
    args = ap.parse_args(argv)
    if args.size <= 100 or args.obstacles < 0:
        print(f"worlds: error: --size must be over 100 m and --obstacles >= 0 (got {args.size}, {args.obstacles})",
              file=sys.stderr)
        return 2
    try:
        doc = WORLDS[args.world](args)
    except ValueError as e:
        print(f"worlds: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(doc, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
