//! Shortest-path distance tables, one per agent goal.

use std::collections::VecDeque;

use cpl_common::{Cell, Env};

/// `table(i)[c]` is the 4-connected distance from cell `c` to agent `i`'s
/// goal (`cpl_common::grid::UNREACHABLE` where there is no path). Buffers are
/// kept across episodes.
#[derive(Clone, Debug, Default)]
pub struct DistanceTables {
    tables: Vec<Vec<u32>>,
    queue: VecDeque<Cell>,
}

impl DistanceTables {
    /// Recomputes the tables for the goals of `env`.
    pub fn reset(&mut self, env: &Env) {
        let k = env.num_agents();
        self.tables.resize_with(k, Vec::new);
        for (table, &goal) in self.tables.iter_mut().zip(env.goals()) {
            env.grid().distances_into(goal, table, &mut self.queue);
        }
    }

    pub fn table(&self, agent: usize) -> &[u32] {
        &self.tables[agent]
    }

    pub fn get(&self, agent: usize, cell: Cell) -> u32 {
        self.tables[agent][cell as usize]
    }
}
