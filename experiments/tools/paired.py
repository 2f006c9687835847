#!/usr/bin/env python3
"""Two policies on the same worlds, world by world (experiments/2026-12-23-stage3-inherits-replay-again/).

    experiments/tools/paired.py A_DIR B_DIR [LABEL_A LABEL_B]

A_DIR and B_DIR are two `cpl-actor eval --out` folders over one instance
set (eval_8.sh leaves them as ROOT/LABEL-SET-MODE). For each density and in
all, it counts the worlds both solve, A alone solves and B alone solves.
The difference B - A is (B alone) - (A alone); on the same worlds its
standard error is sqrt(A alone + B alone) (McNemar's), which is smaller
than the sqrt(2) * 9 worlds an unpaired comparison of two 400-world rows
would carry, and the two-sided exact sign test on the discordant worlds
says how often chance alone would give a split at least that uneven.
This is the evaluation's noise only: two training runs of one arm differ
by more (experiments/2026-12-23-stage3-inherits-replay-again/ says by how much). Standard library only.
"""
import glob
import math
import os
import re
import sys

NAME = re.compile(r"^(\d+)_([0-9.]+)_(\d+)\.txt$")


def solved(folder):
    """{(agents, density, id): (solved, starts and goals)} from a folder's result files."""
    out = {}
    for path in glob.glob(os.path.join(folder, "*.txt")):
        m = NAME.match(os.path.basename(path))
        if not m:
            continue
        header = {}
        with open(path) as f:
            for line in f:
                if line.startswith("solution="):
                    break
                key, _, value = line.strip().partition("=")
                header[key] = value
        if "solved" not in header:
            sys.exit(f"{path}: no 'solved=' line")
        out[(m.group(1), m.group(2), m.group(3))] = (header["solved"] == "1",
                                                     (header.get("starts"), header.get("goals")))
    if not out:
        sys.exit(f"{folder}: no result files ({{agents}}_{{density}}_{{id}}.txt)")
    return out


def sign_test(a_only, b_only):
    """Two-sided exact binomial p-value of a split at least this uneven, p = 1/2."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def main():
    if len(sys.argv) not in (3, 5):
        sys.exit(__doc__.strip())
    a_dir, b_dir = sys.argv[1:3]
    la, lb = sys.argv[3:5] if len(sys.argv) == 5 else ("A", "B")
    a, b = solved(a_dir), solved(b_dir)
    if a.keys() != b.keys():
        only = sorted(a.keys() ^ b.keys())[:3]
        sys.exit(f"the folders hold different worlds (e.g. {only}): compare runs over one instance set")
    differ = sorted(k for k in a if a[k][1] != b[k][1])
    if differ:
        name = "_".join(differ[0])
        sys.exit(f"{name}.txt has other starts or goals in {b_dir} than in {a_dir}: "
                 "compare runs over one instance set")
    a = {k: v[0] for k, v in a.items()}
    b = {k: v[0] for k, v in b.items()}
    densities = sorted({k[1] for k in a}, key=float)
    print(f"density,{la},{lb},both,{la}_only,{lb}_only,diff,se,p")
    for d in densities + ["all"]:
        keys = [k for k in a if d == "all" or k[1] == d]
        both = sum(a[k] and b[k] for k in keys)
        a_only = sum(a[k] and not b[k] for k in keys)
        b_only = sum(b[k] and not a[k] for k in keys)
        se = math.sqrt(a_only + b_only)
        print(f"{d},{both + a_only},{both + b_only},{both},{a_only},{b_only},{b_only - a_only:+d},{se:.1f},"
              f"{sign_test(a_only, b_only):.3f}")


if __name__ == "__main__":
    main()
