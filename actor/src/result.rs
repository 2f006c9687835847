//! Result files in the format LaCAM writes, so existing MAPF tools (Kei18's
//! mapf-visualizer among them) read them:
//!
//! ```text
//! agents=2
//! map_file=8_0.1_3.map
//! solver=pibt
//! solved=1
//! soc=11
//! makespan=7
//! comp_time=0
//! ca=0
//! co=0
//! tm=11
//! seed=123
//! starts=(0,0),(5,3),
//! goals=(4,2),(1,1),
//! solution=
//! 0:(0,0),(5,3),
//! 1:(1,0),(4,3),
//! ```
//!
//! `x` is the column and `y` the row; the solution lists every timestep from
//! t = 0 (the starts) to the last executed step. `comp_time` is in
//! milliseconds; `ca`, `co`, `tm` are ours.

use std::fmt::Write as _;

use cpl_common::{Cell, Grid};

use crate::rollout::Rollout;

/// What the result file says besides the trajectory.
pub struct ResultHeader<'a> {
    pub map_file: &'a str,
    pub solver: &'a str,
    pub comp_time_ms: f64,
    pub seed: u64,
}

/// The text of a result file.
pub fn result_text(grid: &Grid, header: &ResultHeader<'_>, r: &Rollout) -> String {
    let m = &r.metrics;
    let mut s = String::with_capacity(64 + r.trajectory.len() * 8);
    let _ = write!(
        s,
        "agents={}\nmap_file={}\nsolver={}\nsolved={}\nsoc={}\nmakespan={}\ncomp_time={:.3}\nca={}\nco={}\ntm={}\nseed={}\n",
        r.agents,
        header.map_file,
        header.solver,
        m.success as u8,
        r.soc,
        m.makespan,
        header.comp_time_ms,
        m.ca,
        m.co,
        m.tm,
        header.seed,
    );
    s.push_str("starts=");
    push_cells(&mut s, grid, r.at(0));
    s.push_str("goals=");
    push_cells(&mut s, grid, &r.goals);
    s.push_str("solution=\n");
    for t in 0..r.timesteps() {
        let _ = write!(s, "{t}:");
        push_cells(&mut s, grid, r.at(t));
    }
    s
}

fn push_cells(s: &mut String, grid: &Grid, cells: &[Cell]) {
    for &c in cells {
        let (x, y) = grid.xy(c);
        let _ = write!(s, "({x},{y}),");
    }
    s.push('\n');
}
