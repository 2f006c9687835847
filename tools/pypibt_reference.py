#!/usr/bin/env python3
"""Kei18's pypibt on the PICO test worlds: the reference for our PIBT.

Usage:
    python3 tools/pypibt_reference.py --instances DIR --out FILE.csv
                                      [--seeds 0 1 2] [--max-steps 256]

Runs the vendored copy of pypibt (tools/pypibt, unmodified, commit
8799b5e117903e8bab386bb9250517f92a29d3e2 of github.com/Kei18/pypibt, MIT)
on every `{agents}_{density}_{id}.map` + `.scen` pair of DIR, once per
tie-breaking seed, with `PIBT.run(max_timestep=256)`: at most 256 steps, the
same cap as the CPL paper's Table II. pypibt stops at the first step on which
every agent stands on its goal; a world is solved when the last configuration
is the goals. Every solution is checked with pypibt's own
`validate_mapf_solution` (the script stops on a violation).

Writes one row per (world, seed): `instance,agents,density,seed,solved,makespan`
(makespan = steps taken, 256 when unsolved), and prints the SR per cell over
the seeds. Needs numpy (`python3 -m venv .venv && .venv/bin/pip install numpy`).
The committed output is tools/pypibt-pico-20x20.csv; actor/tests/cli.rs reads it.
"""

import argparse
import csv
import os
import re
import sys
from collections import defaultdict

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from pypibt import PIBT, get_grid, get_scenario  # noqa: E402
from pypibt.mapf_utils import validate_mapf_solution  # noqa: E402

NAME = re.compile(r"^(\d+)_([0-9.]+)_(\d+)\.map$")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--max-steps", type=int, default=256)
    args = parser.parse_args()

    worlds = []
    for name in sorted(os.listdir(args.instances)):
        m = NAME.match(name)
        if m:
            worlds.append((name[: -len(".map")], int(m.group(1)), m.group(2)))
    if not worlds:
        print(f"{args.instances}: no {{agents}}_{{density}}_{{id}}.map files", file=sys.stderr)
        return 2

    solved = defaultdict(lambda: defaultdict(int))
    rows = []
    for stem, agents, density in worlds:
        grid = get_grid(os.path.join(args.instances, stem + ".map"))
        starts, goals = get_scenario(os.path.join(args.instances, stem + ".scen"), agents)
        if len(starts) != agents:
            print(f"{stem}.scen: {len(starts)} agents, the name says {agents}", file=sys.stderr)
            return 1
        for seed in args.seeds:
            configs = PIBT(grid, starts, goals, seed=seed).run(max_timestep=args.max_steps)
            ok = configs[-1] == goals
            if ok:
                validate_mapf_solution(grid, starts, goals, configs)
            steps = len(configs) - 1
            rows.append((stem, agents, density, seed, int(ok), steps))
            solved[(agents, density)][seed] += int(ok)

    with open(args.out, "w", newline="") as f:
        out = csv.writer(f, lineterminator="\n")
        out.writerow(["instance", "agents", "density", "seed", "solved", "makespan"])
        out.writerows(rows)

    counts = defaultdict(int)
    for _, agents, density in worlds:
        counts[(agents, density)] += 1
    print("agents density worlds " + " ".join(f"SR%(seed {s})" for s in args.seeds))
    for cell in sorted(solved):
        n = counts[cell]
        srs = " ".join(f"{100.0 * solved[cell][s] / n:.0f}" for s in args.seeds)
        print(f"{cell[0]} {cell[1]} {n} {srs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
