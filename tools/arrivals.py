#!/usr/bin/env python3
"""What arrived agents did, from result files (LaCAM result format).

Usage:
    python3 tools/arrivals.py RESULTS_DIR [RESULTS_DIR ...]

For each directory of `{name}.txt` result files (as `cpl-actor eval` writes
them), over the unsolved runs: how many agents per run reached their goal at
some step, how many stand on it at the last step, and how many moves an
agent made after its first arrival. Agents that walk off their goals and
wander show up as many moves after the arrival and few agents on their goals
at the end; agents that park on their goals, as the opposite.
"""
import glob
import re
import sys

POS = re.compile(r"\((\d+),(\d+)\)")


def parse(path):
    keys, solution = {}, []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if re.match(r"^\d+:", line):
                solution.append(POS.findall(line))
            elif "=" in line:
                k, v = line.split("=", 1)
                keys[k] = v
    return keys, POS.findall(keys.get("goals", "")), solution


def main(dirs):
    if not dirs:
        sys.exit(__doc__)
    for d in dirs:
        files = sorted(glob.glob(f"{d}/*.txt"))
        if not files:
            sys.exit(f"{d}: no result files")
        solved = failed = on_goal_at_end = arrived = moves_after = 0
        for path in files:
            keys, goals, solution = parse(path)
            if "solved" not in keys or not solution:
                sys.exit(f"{path}: not a result file (no solved= or no solution lines)")
            if keys["solved"] == "1":
                solved += 1
                continue
            failed += 1
            for i, goal in enumerate(goals):
                times = [t for t, row in enumerate(solution) if row[i] == goal]
                if times:
                    arrived += 1
                    moves_after += sum(solution[t][i] != solution[t - 1][i] for t in range(times[0] + 1, len(solution)))
                on_goal_at_end += solution[-1][i] == goal
        per = max(failed, 1)
        print(
            f"{d}: {solved} solved, {failed} unsolved; per unsolved run: {arrived / per:.2f} agents arrived at some step, "
            f"{on_goal_at_end / per:.2f} on their goals at the end; {moves_after / max(arrived, 1):.1f} moves per "
            f"arrived agent after its first arrival"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
