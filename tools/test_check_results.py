"""Tests for tools/check_results.py (stdlib unittest).

Run from the repo root:  python3 -m unittest tools/test_check_results.py
"""

import contextlib
import io
import os
import subprocess
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import check_results  # noqa: E402

CHECKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "check_results.py")

# 5 x 3 map, one obstacle at (2,1)
MAP = [".....",
       "..@..",
       "....."]


def write_instance(d, name, agents, grid=MAP):
    """agents: list of (start, goal)."""
    h, w = len(grid), len(grid[0])
    with open(os.path.join(d, name + ".map"), "w") as f:
        f.write(f"type octile\nheight {h}\nwidth {w}\nmap\n" + "\n".join(grid) + "\n")
    with open(os.path.join(d, name + ".scen"), "w") as f:
        f.write("version 1\n")
        for (sx, sy), (gx, gy) in agents:
            f.write(f"0\t{name}.map\t{w}\t{h}\t{sx}\t{sy}\t{gx}\t{gy}\t0\n")


def fmt(ps):
    return "".join(f"({x},{y})," for x, y in ps)


def edit(path, old, new):
    with open(path) as f:
        text = f.read()
    assert old in text
    with open(path, "w") as f:
        f.write(text.replace(old, new))


def true_metrics(agents, steps):
    """Correct solved/makespan/soc/tm computed straightforwardly."""
    goals = [g for _, g in agents]
    last = len(steps) - 1
    solved = int(list(steps[-1]) == goals)
    soc = 0
    for i, g in enumerate(goals):
        if steps[-1][i] != g:
            soc += last
            continue
        t = last
        while t > 0 and steps[t - 1][i] == g:
            t -= 1
        soc += t
    tm = sum(steps[t][i] != steps[t - 1][i]
             for t in range(1, len(steps)) for i in range(len(agents)))
    return solved, last, soc, tm


def write_result(d, name, agents, steps, max_steps=256, drop_lines=(), **over):
    """Writes a result whose header is correct for `steps` unless overridden.

    `over` values replace key values (None removes the key)."""
    solved, last, soc, tm = true_metrics(agents, steps)
    keys = {
        "agents": len(agents),
        "map_file": name + ".map",
        "solver": "test",
        "solved": solved,
        "soc": soc,
        "makespan": last if solved else max_steps,
        "comp_time": 1,
        "ca": 0,
        "co": 0,
        "tm": tm,
        "starts": fmt([s for s, _ in agents]),
        "goals": fmt([g for _, g in agents]),
    }
    keys.update(over)
    lines = [f"{k}={v}" for k, v in keys.items() if v is not None]
    lines.append("solution=")
    for t, ps in enumerate(steps):
        if t not in drop_lines:
            lines.append(f"{t}:{fmt(ps)}")
    with open(os.path.join(d, name + ".txt"), "w") as f:
        f.write("\n".join(lines) + "\n")


# A correct two-agent solution: agent 0 (0,0)->(2,0), agent 1 (4,2)->(3,0)
GOOD_AGENTS = [((0, 0), (2, 0)), ((4, 2), (3, 0))]
GOOD_STEPS = [
    [(0, 0), (4, 2)],
    [(1, 0), (4, 1)],
    [(2, 0), (4, 0)],
    [(2, 0), (3, 0)],
]


class CheckerTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.inst = os.path.join(self.tmp.name, "inst")
        self.res = os.path.join(self.tmp.name, "res")
        os.mkdir(self.inst)
        os.mkdir(self.res)

    def tearDown(self):
        self.tmp.cleanup()

    def run_checker(self, *extra):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = check_results.main(
                ["--instances", self.inst, "--results", self.res, "--jobs", "1", *extra])
        out = buf.getvalue().splitlines()
        return rc, out[:-1], out[-1] if out else ""

    def case(self, agents, steps, **kw):
        write_instance(self.inst, "a", agents)
        write_result(self.res, "a", agents, steps, **kw)

    def assert_only(self, needle, *extra, count=None):
        """Exactly the violations that contain `needle` (and nothing else)."""
        rc, viol, summary = self.run_checker(*extra)
        self.assertEqual(rc, 1, viol)
        self.assertTrue(viol, "no violation reported")
        for line in viol:
            self.assertIn(needle, line, viol)
            self.assertTrue(line.startswith("a.txt:"), line)
        if count is not None:
            self.assertEqual(len(viol), count, viol)
        self.assertEqual(summary, f"checked 1 files: {len(viol)} violations")
        return viol

    # ---------------- accepted ----------------

    def test_correct_solution_passes(self):
        self.case(GOOD_AGENTS, GOOD_STEPS)
        # non-.txt files must be ignored
        for f in ("summary.csv", "summary.md"):
            with open(os.path.join(self.res, f), "w") as fh:
                fh.write("garbage\n")
        rc, viol, summary = self.run_checker()
        self.assertEqual(viol, [])
        self.assertEqual(summary, "checked 1 files: 0 violations")
        self.assertEqual(rc, 0)

    def test_correct_unsolved_to_cap_passes(self):
        # agent 0 never reaches (4,0); run goes to the cap of 4 steps
        agents = [((0, 0), (4, 0))]
        steps = [[(0, 0)], [(1, 0)], [(0, 0)], [(1, 0)], [(2, 0)]]
        self.case(agents, steps, max_steps=4)
        rc, viol, _ = self.run_checker("--max-steps", "4")
        self.assertEqual((rc, viol), (0, []))

    def test_solved_at_reset_passes(self):
        agents = [((1, 1), (1, 1))]
        self.case(agents, [[(1, 1)]])
        rc, viol, _ = self.run_checker()
        self.assertEqual((rc, viol), (0, []))

    def test_rotation_and_following_allowed(self):
        # 2x2 cycle of four agents rotating: no swap, no vertex conflict
        agents = [((0, 0), (1, 0)), ((1, 0), (1, 1)), ((1, 1), (0, 1)), ((0, 1), (0, 0))]
        steps = [[(0, 0), (1, 0), (1, 1), (0, 1)],
                 [(1, 0), (1, 1), (0, 1), (0, 0)]]
        self.case(agents, steps)
        rc, viol, _ = self.run_checker()
        self.assertEqual((rc, viol), (0, []))

    def test_unknown_keys_and_no_trailing_comma_tolerated(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, foo="bar", seed=42)
        p = os.path.join(self.res, "a.txt")
        edit(p, ",\n", "\n")
        rc, viol, _ = self.run_checker()
        self.assertEqual((rc, viol), (0, []))

    # ---------------- each violation kind ----------------

    def test_vertex_conflict(self):
        agents = [((0, 0), (2, 0)), ((4, 0), (3, 1))]
        steps = [[(0, 0), (4, 0)],
                 [(1, 0), (3, 0)],
                 [(2, 0), (2, 0)],
                 [(2, 0), (3, 0)],
                 [(2, 0), (3, 1)]]
        self.case(agents, steps)
        viol = self.assert_only("vertex conflict", count=1)
        self.assertIn("t=2", viol[0])
        self.assertIn("agents 0,1", viol[0])
        self.assertIn("a.txt:16:", viol[0])  # 12 key lines + solution= + t=0..2

    def test_swap(self):
        agents = [((0, 0), (1, 0)), ((1, 0), (0, 0))]
        steps = [[(0, 0), (1, 0)], [(1, 0), (0, 0)]]
        self.case(agents, steps)
        viol = self.assert_only("edge conflict", count=1)
        self.assertIn("agents 0,1", viol[0])

    def test_jump(self):
        agents = [((0, 0), (2, 0)), ((4, 2), (4, 2))]
        steps = [[(0, 0), (4, 2)], [(2, 0), (4, 2)]]
        self.case(agents, steps)
        viol = self.assert_only("jumps", count=1)
        self.assertIn("agent 0", viol[0])

    def test_diagonal_is_a_jump(self):
        agents = [((0, 0), (1, 1))]
        self.case(agents, [[(0, 0)], [(1, 1)]])
        self.assert_only("jumps", count=1)

    def test_obstacle(self):
        agents = [((2, 0), (2, 2))]
        steps = [[(2, 0)], [(2, 1)], [(2, 2)]]
        self.case(agents, steps)
        viol = self.assert_only("obstacle", count=1)
        self.assertIn("agent 0 at (2, 1)", viol[0])

    def test_off_map(self):
        agents = [((0, 0), (1, 0))]
        steps = [[(0, 0)], [(-1, 0)], [(0, 0)], [(1, 0)]]
        self.case(agents, steps)
        self.assert_only("off the map", count=1)

    def test_wrong_solved_flag_claims_unsolved(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, solved=0, makespan=256)
        rc, viol, _ = self.run_checker()
        self.assertEqual(rc, 1)
        self.assertTrue(any("solved=0 but all agents are on their goals" in l for l in viol), viol)

    def test_wrong_solved_flag_claims_solved(self):
        agents = [((0, 0), (4, 0))]
        steps = [[(0, 0)], [(1, 0)], [(2, 0)]]
        self.case(agents, steps, solved=1, makespan=2)
        rc, viol, _ = self.run_checker()
        self.assertEqual(rc, 1)
        self.assertTrue(any("solved=1 but" in l and "agent 0 not on goal" in l
                            for l in viol), viol)

    def test_unsolved_stopped_before_cap(self):
        agents = [((0, 0), (4, 0))]
        steps = [[(0, 0)], [(1, 0)], [(2, 0)]]
        self.case(agents, steps, makespan=256)
        self.assert_only("unsolved but last timestep is 2", count=1)

    def test_solved_past_cap(self):
        self.case(GOOD_AGENTS, GOOD_STEPS)
        self.assert_only("exceeds max-steps=2", "--max-steps", "2", count=1)

    def test_run_continued_after_success(self):
        agents = [((0, 0), (1, 0))]
        steps = [[(0, 0)], [(1, 0)], [(0, 0)], [(1, 0)]]
        self.case(agents, steps)
        self.assert_only("run continued", count=1)

    def test_wrong_makespan(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, makespan=4)
        self.assert_only("makespan=4", count=1)

    def test_wrong_makespan_unsolved(self):
        agents = [((0, 0), (4, 0))]
        steps = [[(0, 0)], [(1, 0)], [(0, 0)], [(1, 0)], [(2, 0)]]
        self.case(agents, steps, makespan=3)
        self.assert_only("makespan=3 but unsolved", "--max-steps", "4", count=1)

    def test_wrong_soc(self):
        # true soc: agent 0 at goal from t=2, agent 1 from t=3 -> 5
        self.case(GOOD_AGENTS, GOOD_STEPS, soc=6)
        viol = self.assert_only("soc=6", count=1)
        self.assertIn("recomputed 5", viol[0])

    def test_soc_counts_leaving_goal(self):
        # agent 0 reaches its goal at t=1, leaves, returns at t=3 -> T_0 = 3
        agents = [((0, 0), (1, 0)), ((4, 2), (4, 0))]
        steps = [[(0, 0), (4, 2)], [(1, 0), (4, 1)], [(1, 1), (4, 0)], [(1, 0), (4, 0)]]
        self.case(agents, steps, soc=3)  # 1 + 2 would be the naive "first arrival"
        viol = self.assert_only("soc=3", count=1)
        self.assertIn("recomputed 5", viol[0])

    def test_wrong_tm(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, tm=99)
        self.assert_only("tm=99", count=1)

    def test_wrong_starts(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, starts=fmt([(0, 0), (4, 1)]))
        viol = self.assert_only("starts= mismatch", count=1)
        self.assertIn("agent 1", viol[0])

    def test_wrong_goals(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, goals=fmt([(2, 0)]))
        self.assert_only("goals=", count=1)

    def test_t0_differs_from_starts(self):
        agents = [((0, 0), (1, 0))]
        write_instance(self.inst, "a", agents)
        write_result(self.res, "a", [((1, 1), (1, 0))], [[(1, 1)], [(1, 0)]],
                     starts=fmt([(0, 0)]))
        viol = self.assert_only("t=0 differs", count=1)
        self.assertIn("agent 0", viol[0])

    def test_missing_timestep(self):
        self.case(GOOD_AGENTS, GOOD_STEPS, drop_lines=(1,))
        rc, viol, _ = self.run_checker()
        self.assertEqual(rc, 1)
        self.assertTrue(any("timestep 2 where 1 expected" in l for l in viol), viol)

    def test_wrong_position_count(self):
        self.case(GOOD_AGENTS, GOOD_STEPS)
        p = os.path.join(self.res, "a.txt")
        edit(p, "2:(2,0),(4,0),", "2:(2,0),")
        rc, viol, _ = self.run_checker()
        self.assertEqual(rc, 1)
        self.assertTrue(any("t=2 has 1 positions, expected 2" in l for l in viol), viol)

    def test_uses_first_k_scen_rows(self):
        write_instance(self.inst, "a", GOOD_AGENTS + [((0, 2), (1, 2))])
        write_result(self.res, "a", GOOD_AGENTS, GOOD_STEPS)
        rc, viol, _ = self.run_checker()
        self.assertEqual((rc, viol), (0, []))

    def test_missing_instance(self):
        self.case(GOOD_AGENTS, GOOD_STEPS)
        write_result(self.res, "b", GOOD_AGENTS, GOOD_STEPS)
        rc, viol, summary = self.run_checker()
        self.assertEqual(rc, 1)
        self.assertEqual(len(viol), 1, viol)
        self.assertIn("b.txt", viol[0])
        self.assertIn("instance missing", viol[0])
        self.assertEqual(summary, "checked 2 files: 1 violations")

    def test_require_all_reports_instance_without_result(self):
        self.case(GOOD_AGENTS, GOOD_STEPS)
        write_instance(self.inst, "c", GOOD_AGENTS)
        rc, viol, _ = self.run_checker()
        self.assertEqual((rc, viol), (0, []))
        rc, viol, _ = self.run_checker("--require-all")
        self.assertEqual(rc, 1)
        self.assertEqual(len(viol), 1, viol)
        self.assertIn("missing result for instance c", viol[0])

    # ---------------- randomized cross-check ----------------

    def test_random_against_naive_reference(self):
        """Random (often illegal) trajectories: the checker's conflict, jump,
        obstacle and off-map findings equal those of a naive reference."""
        import random
        import re
        rng = random.Random(1234)
        grid = ["......",
                ".@..@.",
                "......",
                "..@...",
                "......"]
        W, H = 6, 5
        free = [(x, y) for y in range(H) for x in range(W) if grid[y][x] == "."]
        free_set = set(free)
        moves = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
        kinds, clean = {}, 0
        for trial in range(300):
            legal = trial % 2
            k = rng.randint(2, 6)
            cells = rng.sample(free, 2 * k)
            agents = list(zip(cells[:k], cells[k:]))
            steps = [[s for s, _ in agents]]
            for t in range(rng.randint(1, 12)):
                nxt = []
                for x, y in steps[-1]:
                    if legal:  # only stays and moves onto free cells
                        opts = [(x + dx, y + dy) for dx, dy in moves
                                if (x + dx, y + dy) in free_set
                                and (x + dx, y + dy) not in nxt]
                        nxt.append(rng.choice(opts) if opts else (x, y))
                        continue
                    r = rng.random()
                    if r < 0.05:
                        dx, dy = rng.choice([(2, 0), (1, 1), (0, -2)])
                    else:
                        dx, dy = rng.choice(moves)
                    nxt.append((x + dx, y + dy))
                if rng.random() < (0.1 if legal else 0.3):  # provoke swaps
                    i, j = rng.sample(range(k), 2)
                    nxt[i], nxt[j] = steps[-1][j], steps[-1][i]
                steps.append(nxt)
            # naive reference
            want = set()
            for t, ps in enumerate(steps):
                for i, (x, y) in enumerate(ps):
                    if not (0 <= x < W and 0 <= y < H):
                        want.add(("offmap", t, i))
                    elif grid[y][x] != ".":
                        want.add(("obstacle", t, i))
                for i in range(k):
                    for j in range(i + 1, k):
                        if ps[i] == ps[j]:
                            want.add(("vertex", t, i, j))
                if t:
                    qs = steps[t - 1]
                    for i in range(k):
                        if abs(ps[i][0] - qs[i][0]) + abs(ps[i][1] - qs[i][1]) > 1:
                            want.add(("jump", t, i))
                        for j in range(i + 1, k):
                            if ps[i] != qs[i] and ps[i] == qs[j] and ps[j] == qs[i]:
                                want.add(("swap", t, i, j))
            write_instance(self.inst, "a", agents, grid)
            write_result(self.res, "a", agents, steps, max_steps=len(steps) - 1)
            rc, viol, _ = self.run_checker("--max-steps", str(len(steps) - 1))
            got = set()
            for line in viol:
                m = re.search(r"t=(\d+) (off the map|on an obstacle): (.*)", line)
                if m:
                    kind = "offmap" if m.group(2) == "off the map" else "obstacle"
                    for a in re.findall(r"agent (\d+)", m.group(3)):
                        got.add((kind, int(m.group(1)), int(a)))
                    continue
                m = re.search(r"t=(\d+) vertex conflict at .*: agents ([\d,]+)", line)
                if m:
                    ids = sorted(map(int, m.group(2).split(",")))
                    for x in range(len(ids)):
                        for y in range(x + 1, len(ids)):
                            got.add(("vertex", int(m.group(1)), ids[x], ids[y]))
                    continue
                m = re.search(r"t=\d+->(\d+) agent (\d+) jumps", line)
                if m:
                    got.add(("jump", int(m.group(1)), int(m.group(2))))
                    continue
                m = re.search(r"t=\d+->(\d+) edge conflict .*: agents (\d+),(\d+)", line)
                if m:
                    got.add(("swap", int(m.group(1)), int(m.group(2)), int(m.group(3))))
                    continue
                if "run continued" in line:  # random walk hit all goals early
                    continue
                # the header is computed from the true trajectory, so nothing else
                self.fail(f"unexpected violation in trial {trial}: {line}")
            self.assertEqual(got, want, f"trial {trial}: {steps}")
            if not viol:
                self.assertEqual(rc, 0)
            clean += not want
            for w in want:
                kinds[w[0]] = kinds.get(w[0], 0) + 1
        # the random cases exercised every kind, and some were clean
        self.assertEqual(set(kinds), {"offmap", "obstacle", "vertex", "jump", "swap"})
        self.assertGreater(clean, 20)

    # ---------------- CLI ----------------

    def test_cli_exit_codes(self):
        def cli(*args):
            return subprocess.run([sys.executable, CHECKER, *args],
                                  capture_output=True, text=True)
        # no .txt files
        r = cli("--instances", self.inst, "--results", self.res)
        self.assertEqual(r.returncode, 2)
        # missing dir
        r = cli("--instances", self.inst, "--results", os.path.join(self.res, "nope"))
        self.assertEqual(r.returncode, 2)
        # missing argument
        r = cli("--instances", self.inst)
        self.assertEqual(r.returncode, 2)
        self.case(GOOD_AGENTS, GOOD_STEPS)
        r = cli("--instances", self.inst, "--results", self.res)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        self.assertEqual(r.stdout.strip(), "checked 1 files: 0 violations")
        write_result(self.res, "a", GOOD_AGENTS, GOOD_STEPS, soc=1)
        r = cli("--instances", self.inst, "--results", self.res)
        self.assertEqual(r.returncode, 1)
        self.assertTrue(r.stdout.strip().endswith("checked 1 files: 1 violations"))

    def test_parallel_matches_serial(self):
        for n in range(10):
            write_instance(self.inst, f"i{n}", GOOD_AGENTS)
            write_result(self.res, f"i{n}", GOOD_AGENTS, GOOD_STEPS,
                         soc=(5 if n % 3 else 7))
        serial = self.run_checker()
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = check_results.main(["--instances", self.inst, "--results", self.res,
                                     "--jobs", "2"])
        out = buf.getvalue().splitlines()
        self.assertEqual((rc, out[:-1], out[-1]), serial)
        self.assertEqual(serial[2], "checked 10 files: 4 violations")


if __name__ == "__main__":
    unittest.main()
