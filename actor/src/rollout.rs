//! Running one episode of a policy on an instance and keeping its trajectory.

use cpl_common::{Action, Cell, Env, EpisodeMetrics, Instance, VertexRule};

use crate::policy::Policy;

/// A finished episode: what happened, step by step, and its metrics.
#[derive(Clone, Debug, PartialEq)]
pub struct Rollout {
    pub agents: usize,
    /// Positions at t = 0 (the starts) up to the last executed step,
    /// `agents` cells per timestep.
    pub trajectory: Vec<Cell>,
    pub goals: Vec<Cell>,
    pub metrics: EpisodeMetrics,
    /// Sum of costs: per agent, the first timestep from which it stays on
    /// its goal to the end (the last timestep if it ends elsewhere).
    pub soc: u64,
}

impl Rollout {
    /// Timesteps recorded, starts included.
    pub fn timesteps(&self) -> usize {
        self.trajectory.len() / self.agents.max(1)
    }

    pub fn at(&self, t: usize) -> &[Cell] {
        &self.trajectory[t * self.agents..(t + 1) * self.agents]
    }
}

/// Runs `policy` on `instance` until success or `max_steps`, with `rule`
/// settling vertex conflicts.
pub fn rollout(instance: &Instance, policy: &mut dyn Policy, max_steps: u32, seed: u64, rule: VertexRule) -> Rollout {
    let mut env = Env::new(instance, max_steps).with_vertex_rule(rule);
    policy.reset(&env, seed);
    let k = env.num_agents();
    let mut actions = vec![Action::Stay; k];
    let mut trajectory = Vec::with_capacity(k * 64);
    trajectory.extend_from_slice(env.positions());
    while !env.is_done() {
        policy.act(&env, &mut actions);
        env.step(&actions);
        trajectory.extend_from_slice(env.positions());
    }
    let goals = instance.goals.clone();
    let soc = sum_of_costs(&trajectory, &goals);
    Rollout { agents: k, trajectory, goals, metrics: env.metrics(), soc }
}

/// Sum over agents of the first timestep from which the agent stays on its
/// goal until the end of `trajectory` (the last timestep if it ends off it).
pub fn sum_of_costs(trajectory: &[Cell], goals: &[Cell]) -> u64 {
    let k = goals.len();
    if k == 0 {
        return 0;
    }
    let last = trajectory.len() / k - 1;
    let mut soc = 0u64;
    for (i, &g) in goals.iter().enumerate() {
        let mut t = last;
        if trajectory[last * k + i] == g {
            while t > 0 && trajectory[(t - 1) * k + i] == g {
                t -= 1;
            }
        }
        soc += t as u64;
    }
    soc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn soc_counts_the_last_arrival() {
        // Agent 0 reaches its goal (5) at t=1, leaves at t=2, returns at t=3.
        // Agent 1 sits on its goal (9) throughout: cost 0.
        let traj = [4, 9, 5, 9, 6, 9, 5, 9];
        assert_eq!(sum_of_costs(&traj, &[5, 9]), 3);
        // Agent 0 never ends on its goal: cost = last timestep.
        assert_eq!(sum_of_costs(&traj, &[7, 9]), 3);
    }
}
