"""`companion schema`: the JSON Schema of mission files (missions/schema/mission.schema.json), or the table of
every optional field and its default, both generated from the mission model (companion/world/mission.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from companion.commands.options import bad_input
from companion.exitcode import ExitCode
from companion.outputs import check_writable
from companion.world.mission import json_schema, tunables_table


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schema", help="print the JSON Schema of mission files", allow_abbrev=False)
    p.add_argument("--out", metavar="FILE", help="write it to FILE (missions/schema/mission.schema.json)")
    p.add_argument("--table", action="store_true", help="a Markdown table of the defaults instead")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.out and (problem := check_writable("--out", args.out)):
        return bad_input(problem)
    text = tunables_table() if args.table else json.dumps(json_schema(), indent=2) + "\n"
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return ExitCode.OK
