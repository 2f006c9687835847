#!/usr/bin/env python3
"""The share of agents standing on their goals at the last step, over an
eval folder's per-world files (`cpl-actor eval --out DIR`).

    experiments/tools/on_goal.py DIR [DIR ...]

SR counts a world only when every agent is on its goal at once; where SR
sits near 0 (crowded worlds, the 8-agent 10x10 proxy) it cannot tell two
policies apart, and this graded figure can. Prints one line per folder:
DIR, worlds, mean share on goal, and the standard error of that mean.
Standard library only; the files are read by stuck.py's `load`.
"""
import math
import pathlib
import sys

from stuck import load


def share_on_goal(path):
    _, goals, steps = load(path)
    return sum(p == g for p, g in zip(steps[-1], goals)) / len(goals)


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__.strip())
    for d in sys.argv[1:]:
        files = sorted(pathlib.Path(d).glob("*.txt"))
        if not files:
            sys.exit(f"{d}: no per-world .txt files (is it a `cpl-actor eval --out` folder?)")
        shares = [share_on_goal(p) for p in files]
        n = len(shares)
        mean = sum(shares) / n
        sd = math.sqrt(sum((s - mean) ** 2 for s in shares) / (n - 1)) if n > 1 else 0.0
        print(f"{d},{n},{mean:.4f},{sd / math.sqrt(n):.4f}")


if __name__ == "__main__":
    main()
