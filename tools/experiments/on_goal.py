#!/usr/bin/env python3
"""The share of agents standing on their goals at the last step, over an
eval folder's per-world files (`cpl-actor eval --out DIR`).

    tools/experiments/on_goal.py DIR [DIR ...]

SR counts a world only when every agent is on its goal at once; where SR
sits near 0 (crowded worlds, the 8-agent 10x10 proxy) it cannot tell two
policies apart, and this graded figure can. Prints one line per folder:
DIR, worlds, mean share on goal, and the standard error of that mean.
"""
import math
import pathlib
import sys


def parse_cells(text, path, key):
    cells = []
    for cell in text.strip().strip(",").split("),"):
        cell = cell.strip().lstrip("(").rstrip(")")
        if not cell:
            continue
        try:
            x, y = cell.split(",")
            cells.append((int(x), int(y)))
        except ValueError:
            sys.exit(f"{path}: {key}: expected (x,y) pairs, found {cell!r}")
    return cells


def share_on_goal(path):
    goals, last = None, None
    in_solution = False
    for line in path.read_text().splitlines():
        if line.startswith("goals="):
            goals = parse_cells(line[len("goals="):], path, "goals")
        elif line.startswith("solution="):
            in_solution = True
        elif in_solution and ":" in line:
            last = line.split(":", 1)[1]
    if goals is None or last is None:
        sys.exit(f"{path}: expected a goals= line and a solution= block with at least one step")
    final = parse_cells(last, path, "solution")
    if len(final) != len(goals):
        sys.exit(f"{path}: the last step has {len(final)} positions for {len(goals)} goals")
    return sum(p == g for p, g in zip(final, goals)) / len(goals)


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__.strip())
    for d in sys.argv[1:]:
        files = sorted(p for p in pathlib.Path(d).glob("*.txt"))
        if not files:
            sys.exit(f"{d}: no per-world .txt files (is it a `cpl-actor eval --out` folder?)")
        shares = [share_on_goal(p) for p in files]
        n = len(shares)
        mean = sum(shares) / n
        sd = math.sqrt(sum((s - mean) ** 2 for s in shares) / (n - 1)) if n > 1 else 0.0
        print(f"{d},{n},{mean:.4f},{sd / math.sqrt(n):.4f}")


if __name__ == "__main__":
    main()
