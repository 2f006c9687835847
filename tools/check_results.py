#!/usr/bin/env python3
"""Independent checker for MAPF solution files (LaCAM result format).

Usage:
    python3 tools/check_results.py --instances DIR --results DIR [--max-steps 256]
                                   [--jobs N] [--require-all]

Everything is re-implemented from the file formats (MovingAI .map/.scen and
the LaCAM result .txt); no project code is used, so the checker can catch bugs
in the code that writes the files.

For each `{name}.txt` in the results dir (other files are ignored) the instance
`{name}.map` + `{name}.scen` is loaded and, with k = agents=, checked:

 1. starts= / goals= equal the first k scen rows; the t=0 line equals the
    starts; timesteps are 0,1,2,... consecutive; each line has exactly k
    positions;
 2. every position is inside the map and on a passable cell;
 3. between consecutive timesteps each agent stays or moves to a 4-neighbour;
 4. no vertex conflict and no edge (swap) conflict;
 5. solved=1 iff all agents are on their goals at the last timestep; no
    earlier timestep has all agents on their goals (the run stops at first
    success; checked for unsolved runs too); solved -> makespan == last
    timestep index; unsolved -> last timestep index == max-steps and
    makespan == max-steps; no run goes past max-steps;
 6. soc == sum_i T_i, T_i = earliest t such that agent i is on its goal at
    every timestep t..last (T_i = last if it is off its goal at the last one);
 7. tm (if present) == number of (agent, step) pairs whose position changed.
 Also: required keys present and integer (agents, solved, soc, makespan,
 starts, goals, solution=), no duplicate keys, well-formed lines. soc/tm are
 only recomputed when every timestep line is present and has k positions
 (otherwise one "soc/tm not checked" violation is reported). ca, co,
 comp_time, map_file, solver and unknown keys are not checked.

Results whose instance is missing are reported. With --require-all, instances
in the instances dir that have no result are reported too.

Output: one line per violation `FILE:LINE: message`, then
`checked N files: V violations`. Exit 0 if no violations, 1 if any, 2 on
usage errors (missing dirs, no .txt files).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from itertools import repeat
from operator import add, eq, ne, sub

PASSABLE = frozenset(".GS")

# ---------------------------------------------------------------------------
# Instance parsing
# ---------------------------------------------------------------------------


class InstanceError(Exception):
    pass


class Grid:
    __slots__ = ("width", "height", "blocked")

    def __init__(self, width: int, height: int, blocked: set):
        self.width = width
        self.height = height
        self.blocked = blocked  # set of (x, y) blocked cells inside the map


def parse_map(path: str) -> Grid:
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()
    height = width = None
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        i += 1
        if not s:
            continue
        low = s.lower()
        if low == "map":
            break
        parts = low.split()
        if parts[0] == "height" and len(parts) == 2:
            height = int(parts[1])
        elif parts[0] == "width" and len(parts) == 2:
            width = int(parts[1])
        elif parts[0] == "type":
            pass
        else:
            raise InstanceError(f"{path}:{i}: unexpected header line {s!r}")
    else:
        raise InstanceError(f"{path}: no 'map' line")
    if height is None or width is None:
        raise InstanceError(f"{path}: missing height or width")
    rows = lines[i:i + height]
    if len(rows) < height:
        raise InstanceError(f"{path}: expected {height} rows, found {len(rows)}")
    blocked = set()
    for y, row in enumerate(rows):
        row = row.rstrip("\r\n")
        if len(row) < width:
            raise InstanceError(
                f"{path}:{i + y + 1}: row has {len(row)} chars, expected {width}")
        for x in range(width):
            if row[x] not in PASSABLE:
                blocked.add((x, y))
    return Grid(width, height, blocked)


def parse_scen(path: str) -> list:
    """Rows as tuples (start, goal) with start/goal = (x, y)."""
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        if n == 1 and line.strip().lower().startswith("version"):
            continue
        parts = line.rstrip("\r\n").split("\t")
        if len(parts) < 9:
            parts = line.split()
        if len(parts) < 9:
            raise InstanceError(f"{path}:{n}: scen row has {len(parts)} fields, expected 9")
        try:
            sx, sy, gx, gy = (int(parts[j]) for j in (4, 5, 6, 7))
        except ValueError:
            raise InstanceError(f"{path}:{n}: non-integer coordinate in scen row")
        rows.append(((sx, sy), (gx, gy)))
    return rows


# ---------------------------------------------------------------------------
# Result parsing helpers
# ---------------------------------------------------------------------------

# A position list: (x,y) tuples separated by single commas, one trailing comma
# allowed, whitespace tolerated.
_POS_LIST = re.compile(r"\s*(?:\(\s*-?\d+\s*,\s*-?\d+\s*\)\s*(?:,\s*|$))*")
_POS = re.compile(r"\(\s*(-?\d+)\s*,\s*(-?\d+)\s*\)")


def parse_positions(s: str):
    """Parse '(x,y),(x,y),...' -> list of (x, y), or None if malformed."""
    if not _POS_LIST.fullmatch(s):
        return None
    return [(int(x), int(y)) for x, y in _POS.findall(s)]


def fmt_agents(ids) -> str:
    ids = sorted(ids)
    return ("agent " if len(ids) == 1 else "agents ") + ",".join(map(str, ids))


class Codec:
    """Cell encoding for one map size.

    In-map (x, y) is the int y*Wp + x with Wp = 2*W, so that
      * a stay or 4-neighbour move changes the code by exactly 0, +-1 or +-Wp
        (|dx| <= W-1 < Wp/2, so the difference determines (dx, dy));
      * p + c (the doubled edge midpoint) identifies the undirected edge
        {p, c} of a legal move (x1+x2 <= 2W-2 < Wp), which makes swaps show up
        as repeated sums.
    Off-map positions are kept as (x, y) tuples, never equal to an int cell.
    `lut` maps the canonical text 'x,y' of every in-map cell to its code, so
    canonical solution lines are decoded without int() calls.
    """

    _cache = {}
    LUT_MAX_CELLS = 1 << 19

    def __new__(cls, W, H):
        key = (W, H)
        c = cls._cache.get(key)
        if c is None:
            c = object.__new__(cls)
            c.W, c.H, c.Wp = W, H, max(2 * W, 2)
            if W * H <= cls.LUT_MAX_CELLS:
                Wp = c.Wp
                c.lut = {f"{x},{y}": y * Wp + x for y in range(H) for x in range(W)}
            else:
                c.lut = None
            cls._cache[key] = c
        return c

    def enc(self, x, y):
        if 0 <= x < self.W and 0 <= y < self.H:
            return y * self.Wp + x
        return (x, y)

    def dec(self, c):
        return c if type(c) is tuple else (c % self.Wp, c // self.Wp)

    def parse_line(self, rest: str):
        """(cells, all_on_map) of a solution line body; cells None if malformed."""
        s = rest.strip()
        if s.endswith(","):
            s = s[:-1]
        if not s:
            return [], True
        lut = self.lut
        if lut is not None and s[0] == "(" and s[-1] == ")":
            cells = list(map(lut.get, s[1:-1].split("),(")))
            if None not in cells:
                return cells, True
        pos = parse_positions(rest)
        if pos is None:
            return None, False
        enc = self.enc
        cells = [enc(x, y) for x, y in pos]
        return cells, tuple not in map(type, cells)


# ---------------------------------------------------------------------------
# Checking one result file
# ---------------------------------------------------------------------------


def check_file(res_path: str, inst_dir: str, max_steps: int) -> list:
    """Returns a list of violation strings."""
    fname = os.path.basename(res_path)
    name = fname[:-4]
    out = []

    def v(line, msg):
        out.append(f"{fname}:{line}: {msg}" if line else f"{fname}: {msg}")

    map_path = os.path.join(inst_dir, name + ".map")
    scen_path = os.path.join(inst_dir, name + ".scen")
    missing = [p for p in (map_path, scen_path) if not os.path.isfile(p)]
    if missing:
        v(0, "instance missing: " + ", ".join(os.path.basename(p) for p in missing))
        return out
    try:
        grid = parse_map(map_path)
        scen = parse_scen(scen_path)
    except (InstanceError, ValueError, OSError) as e:
        v(0, f"cannot read instance: {e}")
        return out
    W, H = grid.width, grid.height
    codec = Codec(W, H)
    Wp, enc, dec = codec.Wp, codec.enc, codec.dec

    # ---- parse the result file ----
    try:
        with open(res_path, "r", encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as e:
        v(0, f"cannot read: {e}")
        return out

    keys = {}  # key -> (value, line number)
    steps = []  # (line_no, t_label, cells, all_on_map)
    in_solution = False
    parse_line = codec.parse_line
    for ln, raw in enumerate(lines, 1):
        if in_solution:
            head, sep, rest = raw.partition(":")
            if sep:
                try:
                    t = int(head)
                except ValueError:
                    t = None
                if t is not None:
                    cells, inside = parse_line(rest)
                    if cells is None:
                        v(ln, f"malformed solution line {raw.strip()[:60]!r}")
                    else:
                        steps.append((ln, t, cells, inside))
                    continue
            s = raw.strip()
            if not s:
                continue
            if "=" in s and ":" not in s.partition("=")[0]:
                k_, _, val = s.partition("=")
                if k_.strip() in keys:
                    v(ln, f"duplicate key {k_.strip()!r}")
                else:
                    keys[k_.strip()] = (val.strip(), ln)
                continue
            v(ln, f"malformed solution line {s[:60]!r}")
            continue
        s = raw.strip()
        if not s:
            continue
        if "=" not in s:
            v(ln, f"malformed line {s[:60]!r}")
            continue
        k_, _, val = s.partition("=")
        k_ = k_.strip()
        if k_ == "solution":
            in_solution = True
            if val.strip():
                v(ln, "unexpected content after 'solution='")
            continue
        if k_ in keys:
            v(ln, f"duplicate key {k_!r} (first on line {keys[k_][1]})")
            continue
        keys[k_] = (val.strip(), ln)

    def int_key(key, required=True):
        if key not in keys:
            if required:
                v(0, f"missing key {key}=")
            return None, 0
        val, ln = keys[key]
        try:
            return int(val), ln
        except ValueError:
            v(ln, f"{key}={val!r} is not an integer")
            return None, ln

    k, k_ln = int_key("agents")
    if k is None:
        return out
    if k < 0:
        v(k_ln, f"agents={k} is negative")
        return out
    if k > len(scen):
        v(k_ln, f"agents={k} but scen has only {len(scen)} rows")
        return out
    starts = [r[0] for r in scen[:k]]
    goals = [r[1] for r in scen[:k]]

    # ---- check 1: starts= / goals= ----
    for key, want in (("starts", starts), ("goals", goals)):
        if key not in keys:
            v(0, f"missing key {key}=")
            continue
        val, ln = keys[key]
        got = parse_positions(val)
        if got is None:
            v(ln, f"malformed {key}=")
            continue
        if len(got) != k:
            v(ln, f"{key}= has {len(got)} positions, expected {k}")
        for i in range(min(k, len(got))):
            if got[i] != want[i]:
                v(ln, f"{key}= mismatch for agent {i}: file {got[i]}, scen {want[i]}")

    solved, solved_ln = int_key("solved")
    if solved is not None and solved not in (0, 1):
        v(solved_ln, f"solved={solved} is not 0 or 1")
        solved = None
    soc, soc_ln = int_key("soc")
    makespan, ms_ln = int_key("makespan")
    tm, tm_ln = int_key("tm", required=False)

    if not in_solution:
        v(0, "missing 'solution=' line")
        return out
    if not steps:
        v(0, "solution has no timestep lines")
        return out

    # ---- check 1: timestep labels, counts, t=0 == starts ----
    expected = 0
    for ln, t, _, _ in steps:
        if t != expected:
            v(ln, f"timestep {t} where {expected} expected")
        expected = t + 1
    usable = []  # steps with exactly k positions
    for st in steps:
        if len(st[2]) != k:
            v(st[0], f"t={st[1]} has {len(st[2])} positions, expected {k}")
        else:
            usable.append(st)
    first = steps[0]
    start_cells = [enc(x, y) for x, y in starts]
    if first[1] == 0 and len(first[2]) == k and first[2] != start_cells:
        bad = [i for i in range(k) if first[2][i] != start_cells[i]]
        v(first[0], f"t=0 differs from the scen starts for {fmt_agents(bad)}: " +
          "; ".join(f"agent {i} at {dec(first[2][i])}, start {starts[i]}" for i in bad))

    blocked_cells = {enc(x, y) for x, y in grid.blocked}
    allowed = {0, 1, -1, Wp, -Wp}
    goal_cells = [enc(x, y) for x, y in goals]

    # ---- checks 2, 3, 4 per usable step; tm on the way ----
    moves_total = 0
    prev = None  # (t, cells, inside, distinct)
    for ln, t, cells, inside in usable:
        # check 2: on the map and passable
        if not inside:
            oob = [i for i in range(k) if type(cells[i]) is tuple]
            v(ln, f"t={t} off the map: " + "; ".join(
                f"agent {i} at {cells[i]}" for i in oob))
        if not blocked_cells.isdisjoint(cells):
            obst = [i for i in range(k) if cells[i] in blocked_cells]
            v(ln, f"t={t} on an obstacle: " + "; ".join(
                f"agent {i} at {dec(cells[i])}" for i in obst))
        # check 4: vertex conflicts
        distinct = len(set(cells)) == k
        if not distinct:
            occ = {}
            for i, c in enumerate(cells):
                occ.setdefault(c, []).append(i)
            for c, ids in occ.items():
                if len(ids) > 1:
                    v(ln, f"t={t} vertex conflict at {dec(c)}: {fmt_agents(ids)}")
        if prev is not None and prev[0] == t - 1:
            _, pcells, pinside, pdistinct = prev
            # check 3: stay or move to a 4-neighbour
            legal = False
            if inside and pinside:
                diffs = list(map(sub, cells, pcells))
                moves_total += k - diffs.count(0)
                legal = set(diffs) <= allowed
            else:
                moves_total += k - sum(map(eq, cells, pcells))
            if not legal:
                for i in range(k):
                    (px, py), (x, y) = dec(pcells[i]), dec(cells[i])
                    if abs(x - px) + abs(y - py) > 1:
                        v(ln, f"t={t - 1}->{t} agent {i} jumps ({px}, {py}) -> ({x}, {y})")
            # check 4: edge (swap) conflicts. With legal moves and distinct
            # cells at t-1 and t, a swap <=> two agents with the same p + c.
            if not (legal and pdistinct and distinct
                    and len(set(map(add, pcells, cells))) == k):
                at_prev = {}
                for i, c in enumerate(pcells):
                    at_prev.setdefault(c, []).append(i)
                for i in range(k):
                    a, b = pcells[i], cells[i]
                    if a == b:
                        continue
                    for j in at_prev.get(b, ()):
                        if j > i and cells[j] == a:
                            v(ln, f"t={t - 1}->{t} edge conflict (swap) "
                                  f"{dec(a)}<->{dec(b)}: agents {i},{j}")
        prev = (t, cells, inside, distinct)

    # ---- check 5: solved flag, first success, makespan ----
    last_ln, last_t = steps[-1][0], steps[-1][1]
    last_usable = usable[-1] is steps[-1] if usable else False
    if last_usable:
        last_cells = steps[-1][2]
        all_on_goal = last_cells == goal_cells
        if solved is not None:
            if solved == 1 and not all_on_goal:
                off = [i for i in range(k) if last_cells[i] != goal_cells[i]]
                v(solved_ln, f"solved=1 but at the last timestep t={last_t} "
                             f"{fmt_agents(off)} not on goal")
            elif solved == 0 and all_on_goal:
                v(solved_ln, f"solved=0 but all agents are on their goals at "
                             f"the last timestep t={last_t}")
    for ln, t, cells, _ in usable[:-1] if last_usable else usable:
        if cells == goal_cells:
            v(ln, f"all agents on their goals at t={t}, but the run continued "
                  f"to t={last_t}")
            break
    if last_t > max_steps:
        v(last_ln, f"last timestep {last_t} exceeds max-steps={max_steps}")
    if solved == 1:
        if makespan is not None and makespan != last_t:
            v(ms_ln, f"makespan={makespan} but solved and last timestep is {last_t}")
    elif solved == 0:
        if last_t != max_steps:
            v(last_ln, f"unsolved but last timestep is {last_t}, expected "
                       f"max-steps={max_steps}")
        if makespan is not None and makespan != max_steps:
            v(ms_ln, f"makespan={makespan} but unsolved, expected max-steps={max_steps}")

    # ---- checks 6 and 7: soc and tm (need every line usable) ----
    if len(usable) != len(steps) or any(usable[i][1] != i for i in range(len(usable))):
        if soc is not None or tm is not None:
            v(0, "soc/tm not checked: solution lines are missing or malformed")
        return out
    if soc is not None:
        total = 0
        cols = zip(*(st[2] for st in usable)) if k else ()
        for g, col in zip(goal_cells, cols):
            if col[-1] != g:
                total += last_t
                continue
            off = list(map(ne, col, repeat(g)))
            if True in off:
                total += len(off) - off[::-1].index(True)
            # else: on its goal from t=0 on -> T_i = 0
        if total != soc:
            v(soc_ln, f"soc={soc} but recomputed {total}")
    if tm is not None and moves_total != tm:
        v(tm_ln, f"tm={tm} but recomputed {moves_total}")
    return out


def _check_one(args):
    path, inst_dir, max_steps = args
    try:
        return check_file(path, inst_dir, max_steps)
    except Exception as e:  # never crash the whole run on one weird file
        return [f"{os.path.basename(path)}: checker error: {type(e).__name__}: {e}"]


# ---------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Check MAPF result files against instances.")
    ap.add_argument("--instances", required=True, help="dir with {name}.map and {name}.scen")
    ap.add_argument("--results", required=True, help="dir with {name}.txt result files")
    ap.add_argument("--max-steps", type=int, default=256, help="step cap of the runs (256)")
    ap.add_argument("--jobs", type=int, default=0,
                    help="worker processes (0 = one per CPU, 1 = no subprocesses)")
    ap.add_argument("--require-all", action="store_true",
                    help="also report instances in --instances that have no result")
    a = ap.parse_args(argv)

    for d, what in ((a.instances, "--instances"), (a.results, "--results")):
        if not os.path.isdir(d):
            print(f"error: {what} {d!r} is not a directory", file=sys.stderr)
            return 2
    txts = sorted(f for f in os.listdir(a.results)
                  if f.endswith(".txt") and os.path.isfile(os.path.join(a.results, f)))
    if not txts:
        print(f"error: no .txt result files in {a.results!r}", file=sys.stderr)
        return 2

    tasks = [(os.path.join(a.results, f), a.instances, a.max_steps) for f in txts]
    jobs = a.jobs if a.jobs > 0 else (os.cpu_count() or 1)
    jobs = min(jobs, len(tasks))
    nviol = 0

    def emit(results):
        nonlocal nviol
        for res in results:
            for line in res:
                print(line)
            nviol += len(res)

    if jobs <= 1 or len(tasks) < 8:
        emit(map(_check_one, tasks))
    else:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            emit(pool.map(_check_one, tasks,
                          chunksize=max(1, len(tasks) // (jobs * 8))))

    if a.require_all:
        have = {f[:-4] for f in txts}
        names = os.listdir(a.instances)
        inst = sorted({f[:-5] for f in names if f.endswith(".scen")}
                      & {f[:-4] for f in names if f.endswith(".map")})
        for name in inst:
            if name not in have:
                print(f"{name}.txt: missing result for instance {name}")
                nviol += 1

    print(f"checked {len(txts)} files: {nviol} violations")
    return 0 if nviol == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
