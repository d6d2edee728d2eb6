"""The loss matrix of issue 23: both flavours reach paper-fig6 and concave-trap under 5 % and 20 % loss, with the
built-in sim and with a separate one, over 10 loss seeds each (160 flights with the defaults).

    python tools/loss_matrix.py                                   # the whole matrix -> docs/loss-matrix.md
    python tools/loss_matrix.py --seeds 1 2 --sims builtin --no-docs   # a few, printed

Each flight is a fresh process, in lockstep at `--speedup max` (a loaded machine slows a flight down instead of
changing it), with the loss both ways and the seed given to the sim (`--loss P --fault-seed N`):
- builtin: `companion fly MISSION --autopilot F --loss P --fault-seed N --speedup max`, the sim in the fly process;
- separate: `companion sim --mission MISSION --lockstep --speedup max --loss P --fault-seed N --truth T` in a process
  of its own, and `companion fly MISSION --connect udpin://... --lockstep` against it.
A flight counts as reached when the companion's report says reached (exit 0) and the sim's truth (separate) or the
report (builtin) has no collision. Every flight is bounded: the companion's own timeouts in vehicle time, and a
wall-clock `--timeout` per flight beyond which it is killed and counted as not reached. The flights go to a JSON
Lines file beside the page (`--results`), one a line, so a run that was stopped goes on where it stopped
(`--resume`); the page is generated from that file. Not a test: tests/test_reliability.py flies one seed of each
in the default run and the rest of this matrix as `slow`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
from soak import free_port  # noqa: E402 - the tools' one free-port helper

FLAVOURS = ("px4", "ardupilot")
MISSIONS = ("paper-fig6", "concave-trap")
LOSSES = (0.05, 0.2)
SIMS = ("builtin", "separate")
PY = [sys.executable, "-m", "companion.commands.cli"]
COMMIT = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                        text=True).stdout.strip() or None  # (None outside a git checkout)


def fly_once(sim: str, flavour: str, mission: str, loss: float, seed: int, timeout_s: float) -> dict:
    """One flight; its row: the report's verdict and figures, and the sim's collisions when it has a truth file."""
    mission_file = ROOT / "missions" / f"{mission}.json"
    faults = ["--loss", str(loss), "--fault-seed", str(seed)]
    with tempfile.TemporaryDirectory(prefix="loss-") as tmp:
        report_path, truth_path = Path(tmp) / "report.json", Path(tmp) / "truth.json"
        fly = [*PY, "fly", str(mission_file), "--no-log", "--report", str(report_path), "-q"]
        sim_proc = None
        if sim == "builtin":
            fly += ["--autopilot", flavour, "--speedup", "max", *faults]
        else:
            port = free_port()
            sim_proc = subprocess.Popen([*PY, "sim", "--mission", str(mission_file), "--autopilot", flavour,
                                         "--out", f"udpout:127.0.0.1:{port}", "--lockstep", "--speedup", "max",
                                         "--truth", str(truth_path), "-q", *faults], cwd=ROOT,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            fly += ["--connect", f"udpin://127.0.0.1:{port}", "--lockstep"]
        wall0 = time.monotonic()
        try:
            done = subprocess.run(fly, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
            code, err = done.returncode, done.stderr.strip().splitlines()[-1:] or [""]
        except subprocess.TimeoutExpired:
            code, err = None, [f"killed after {timeout_s:g} s of wall time"]
        finally:
            if sim_proc is not None:
                sim_proc.terminate()  # SIGTERM: it stops and writes its truth
                try:
                    sim_proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    sim_proc.kill()
                    sim_proc.wait()
        wall = time.monotonic() - wall0
        report = json.loads(report_path.read_text()) if report_path.exists() else {}
        truth = json.loads(truth_path.read_text()) if truth_path.exists() else None
    truth_collisions = None if truth is None else len(truth.get("collisions") or [])
    collided = bool(report.get("collided")) or bool(truth_collisions)
    link = report.get("link") or {}
    return {"sim": sim, "flavour": flavour, "mission": mission, "loss": loss, "seed": seed, "exit_code": code,
            "reached": bool(report.get("reached")) and code == 0 and not collided, "ending": report.get("ending"),
            "reason": report.get("reason") or (err[0] if code else None), "collided": collided,
            "truth_collisions": truth_collisions, "flight_time_s": report.get("flight_time_s"),
            "frames_lost": link.get("frames_lost"), "frames_received": link.get("frames_received"),
            "setpoint_rate_hz": report.get("setpoint_rate_hz"), "wall_s": round(wall, 1), "commit": COMMIT}


def page(rows: list[dict], command: str) -> str:
    """The generated Markdown: one line per (flavour, mission, loss, sim), then every flight not reached."""
    lines = ["# The loss matrix: both flavours under 5 % and 20 % loss, two sims, 10 seeds", "",
             f"Generated by `{command}` from `docs/loss-matrix.jsonl` (one flight a line); do not edit by hand. Each "
             "flight in lockstep at `--speedup max`, the loss both ways, the seed the sim's `--fault-seed`. Reached: "
             "the companion's report says reached with exit 0, and no collision in the report or (separate sim) the "
             "sim's truth file.", "",
             "| flavour | mission | loss | sim | reached | seeds | flight s (mean) | frames lost (mean %) | wall s "
             "(mean) |", "|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["flavour"], r["mission"], r["loss"], r["sim"]), []).append(r)
    for (flavour, mission, loss, sim), g in sorted(groups.items(), key=lambda kv: (FLAVOURS.index(kv[0][0]),
                                                                              *kv[0][1:])):
        ok = [r for r in g if r["reached"]]
        times = [r["flight_time_s"] for r in ok if r["flight_time_s"]]
        lost = [100 * r["frames_lost"] / max(r["frames_lost"] + r["frames_received"], 1) for r in g
                if r["frames_lost"] is not None and r["frames_received"]]
        seeds = ",".join(str(r["seed"]) for r in sorted(g, key=lambda r: r["seed"]))
        lines.append(f"| {flavour} | {mission} | {loss:.0%} | {sim} | {len(ok)}/{len(g)} | {seeds} | "
                     f"{sum(times) / len(times) if times else 0:.1f} | {sum(lost) / len(lost) if lost else 0:.1f} | "
                     f"{sum(r['wall_s'] for r in g) / len(g):.1f} |")
    failed = [r for r in rows if not r["reached"]]
    commits = sorted({r.get("commit") or "not recorded" for r in rows})
    wall_min = sum(r["wall_s"] for r in rows) / 60
    lines += ["", f"{len(rows) - len(failed)} of {len(rows)} flights reached; {wall_min:.0f} min of wall time in all; "
              f"flown from commit(s): {', '.join(commits)}.", ""]
    if failed:
        lines += ["Not reached:", "", "| flavour | mission | loss | sim | seed | exit | ending | reason |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['flavour']} | {r['mission']} | {r['loss']:.0%} | {r['sim']} | {r['seed']} | {r['exit_code']} "
                  f"| {r['ending']} | {(r['reason'] or '').replace('|', '/')} |" for r in failed]
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flavours", nargs="+", default=list(FLAVOURS), choices=FLAVOURS)
    ap.add_argument("--missions", nargs="+", default=list(MISSIONS))
    ap.add_argument("--losses", nargs="+", type=float, default=list(LOSSES))
    ap.add_argument("--sims", nargs="+", default=list(SIMS), choices=SIMS)
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(1, 11)))
    ap.add_argument("--timeout", type=float, default=600.0, help="wall seconds a flight may take (default 600)")
    ap.add_argument("--results", type=Path, default=ROOT / "docs" / "loss-matrix.jsonl")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "loss-matrix.md")
    ap.add_argument("--resume", action="store_true", help="keep the flights in --results, fly only the others")
    ap.add_argument("--no-docs", action="store_true", help="print the page, write neither file")
    ap.add_argument("--page-only", action="store_true", help="fly nothing: the page again from --results")
    args = ap.parse_args()
    if args.page_only:
        rows = [json.loads(line) for line in args.results.read_text().splitlines() if line.strip()]
        args.out.write_text(page(rows, "python tools/loss_matrix.py"))
        print(f"wrote {os.path.relpath(args.out, ROOT)} ({len(rows)} flights)")
        return 0

    done: list[dict] = []
    if args.resume and args.results.exists():
        done = [json.loads(line) for line in args.results.read_text().splitlines() if line.strip()]
    have = {(r["sim"], r["flavour"], r["mission"], r["loss"], r["seed"]) for r in done}
    if not args.no_docs:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text("".join(json.dumps(r) + "\n" for r in done))
    todo = [(s, f, m, loss, seed) for seed in args.seeds for s in args.sims for f in args.flavours
            for m in args.missions for loss in args.losses if (s, f, m, loss, seed) not in have]
    rows = list(done)
    for k, case in enumerate(todo, 1):
        row = fly_once(*case, timeout_s=args.timeout)
        rows.append(row)
        print(f"[{k}/{len(todo)}] {' '.join(map(str, case))}: {'reached' if row['reached'] else 'NOT REACHED'} "
              f"({row['ending']}, exit {row['exit_code']}, {row['wall_s']} s)", flush=True)
        if not args.no_docs:
            with args.results.open("a") as f:
                f.write(json.dumps(row) + "\n")
    command = "python tools/loss_matrix.py" + (" --resume" if args.resume else "")
    text = page(rows, command)
    if args.no_docs:
        print(text)
    else:
        args.out.write_text(text)
        print(f"wrote {os.path.relpath(args.out, ROOT)} ({len(rows)} flights)")
    return 0 if all(r["reached"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
