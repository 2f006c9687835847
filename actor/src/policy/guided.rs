//! Guided play: the learned network's Q-values inside PIBT's priority
//! inheritance (`--policy guided:PATH`).
//!
//! Each step every agent's network runs on its own view, as in greedy play,
//! and its Q-values over its legal actions give its order of preference
//! over its next cells. PIBT then assigns the cells: agents decide in
//! priority order (time since the goal was last reached, ties by index),
//! the deciding agent takes its most preferred cell that nobody has
//! reserved, an agent standing there is pushed to decide next (priority
//! inheritance), and an agent that cannot move anywhere stays while its
//! pusher tries its next preference. The joint move is free of vertex and
//! swap conflicts by construction, so standoffs cannot last. What the
//! network sees next comes from the environment, so the action an agent
//! actually took is what its LSTM state sees.
//!
//! How it stays decentralised is in docs/baselines.md, "Guided play".

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use cpl_common::{Action, AgentIndex, Cell, Env, Rng};

use super::network::NetworkDriver;
use super::learned::load_network;
use super::pibt::{Inheritance, Preferences};
use super::{DistanceTables, LearnedError, LearnedOptions, Policy};

/// How an agent's Q-values become its order of preference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GuideOrder {
    /// By Q-value alone (ties in `Action::ALL` order).
    Q,
    /// By `Q - tie * distance to the goal`: a small tie-break toward the
    /// goal.
    QDist { tie: f32 },
    /// By Q-value, but the cells whose Q-value is within `margin` of the
    /// best are in PIBT's own order among themselves (shuffled, then by
    /// distance to the goal): PIBT where the network does not care.
    Margin { margin: f32 },
    /// By distance to the goal, PIBT's order, with the Q-values breaking
    /// its ties (where PIBT draws at random).
    DistQ,
}

/// The default, chosen on the validation worlds (docs/baselines.md,
/// "Guided play"): `margin=5`, PIBT wherever the network's Q-values are
/// within 5 of its best.
impl Default for GuideOrder {
    fn default() -> Self {
        GuideOrder::Margin { margin: 5.0 }
    }
}

impl GuideOrder {
    pub const NAMES: &'static str = "margin[=M] (the default, M = 5), q, q-dist[=TIE], dist-q";
}

impl FromStr for GuideOrder {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (name, value) = match s.split_once('=') {
            Some((n, v)) => (n, Some(v)),
            None => (s, None),
        };
        let number = |default: f32| -> Result<f32, String> {
            match value {
                None => Ok(default),
                Some(v) => match v.parse::<f32>() {
                    Ok(x) if x.is_finite() && x >= 0.0 => Ok(x),
                    _ => Err(format!("guide order '{s}': '{v}' is not a finite number >= 0")),
                },
            }
        };
        match (name, value) {
            ("q", None) => Ok(GuideOrder::Q),
            ("dist-q", None) => Ok(GuideOrder::DistQ),
            ("q-dist", _) => Ok(GuideOrder::QDist { tie: number(0.01)? }),
            ("margin", _) => Ok(GuideOrder::Margin { margin: number(5.0)? }),
            _ => Err(format!("unknown guide order '{s}': expected one of {}", GuideOrder::NAMES)),
        }
    }
}

impl fmt::Display for GuideOrder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GuideOrder::Q => f.write_str("q"),
            GuideOrder::QDist { tie } => write!(f, "q-dist={tie}"),
            GuideOrder::Margin { margin } => write!(f, "margin={margin}"),
            GuideOrder::DistQ => f.write_str("dist-q"),
        }
    }
}

/// The network's preferences, for [`Inheritance`] (guided play, and guided
/// LaCAM's configuration generator).
pub(crate) struct QOrder {
    /// Q-values at the configuration being planned from, `Action::COUNT`
    /// per agent.
    pub(crate) q: Vec<f32>,
    pub(crate) dist: DistanceTables,
    order: GuideOrder,
    /// Probability that an agent's preferences are a random order instead.
    epsilon: f64,
    pub(crate) rng: Rng,
}

impl QOrder {
    pub(crate) fn new(opts: &LearnedOptions) -> QOrder {
        QOrder { q: Vec::new(), dist: DistanceTables::default(), order: opts.guide, epsilon: opts.epsilon, rng: Rng::new(0) }
    }
}

impl Preferences for QOrder {
    fn order(&mut self, env: &Env, i: usize, here: Cell, out: &mut [Cell; 5]) -> usize {
        let grid = env.grid();
        let q = &self.q[i * Action::COUNT..(i + 1) * Action::COUNT];
        let table = self.dist.table(i);
        // (cell, score) for every legal action (one that stays on the grid
        // and off obstacles, from `here`); staying is always legal.
        let mut scored = [(0 as Cell, 0f32); 5];
        let mut n = 0;
        for a in Action::ALL {
            let Some(c) = grid.apply(here, a) else { continue };
            let score = match self.order {
                GuideOrder::QDist { tie } => q[a.index()] - tie * table[c as usize] as f32,
                GuideOrder::Q | GuideOrder::Margin { .. } | GuideOrder::DistQ => q[a.index()],
            };
            scored[n] = (c, score);
            n += 1;
        }
        let scored = &mut scored[..n];
        if self.epsilon > 0.0 && self.rng.unit_f64() < self.epsilon {
            self.rng.shuffle(scored);
        } else {
            // Stable and descending: equal scores keep `Action::ALL` order.
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            if self.order == GuideOrder::DistQ {
                scored.sort_by_key(|&(c, _)| table[c as usize]);
            }
            if let GuideOrder::Margin { margin } = self.order
                && let Some(&(_, best)) = scored.first()
            {
                let near = scored.iter().take_while(|&&(_, s)| best - s <= margin).count();
                // PIBT's own order among them: shuffled, then by distance.
                self.rng.shuffle(&mut scored[..near]);
                scored[..near].sort_by_key(|&(c, _)| table[c as usize]);
            }
        }
        for (slot, &(c, _)) in out.iter_mut().zip(scored.iter()) {
            *slot = c;
        }
        n
    }
}

/// The guided policy (`guided:PATH`).
pub struct Guided {
    driver: NetworkDriver,
    index: AgentIndex,
    prefs: QOrder,
    core: Inheritance,
}

impl Guided {
    pub fn load(path: &Path, opts: LearnedOptions) -> Result<Guided, LearnedError> {
        let (driver, index) = load_network(path, opts)?;
        Ok(Guided { driver, index, prefs: QOrder::new(&opts), core: Inheritance::default() })
    }
}

impl Policy for Guided {
    fn reset(&mut self, env: &Env, seed: u64) {
        self.prefs.rng = Rng::new(seed);
        self.prefs.dist.reset(env);
        self.core.reset(env, &self.prefs.dist);
        // The harness checks team sizes before running (see `eval`), so a
        // failure here is a bug, not bad input.
        self.driver.reset(env).expect("observer for a validated instance");
    }

    fn act(&mut self, env: &Env, actions: &mut [Action]) {
        let q = self.driver.q_values(env, self.index).expect("network step on validated shapes");
        self.prefs.q.clear();
        self.prefs.q.extend_from_slice(q);
        self.core.step(env, &mut self.prefs, actions);
    }

    /// The widest team the network's one-hot index admits.
    fn max_agents(&self) -> Option<usize> {
        Some(self.driver.layout().index_width)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orders_parse_and_print_back() {
        for s in ["q", "q-dist=0.01", "margin=0.5", "dist-q"] {
            let o: GuideOrder = s.parse().unwrap();
            assert_eq!(o.to_string(), s);
        }
        assert_eq!("q-dist".parse::<GuideOrder>(), Ok(GuideOrder::QDist { tie: 0.01 }));
        assert_eq!("margin=2".parse::<GuideOrder>(), Ok(GuideOrder::Margin { margin: 2.0 }));
        let e = "margin=-1".parse::<GuideOrder>().unwrap_err();
        assert!(e.contains("'-1' is not a finite number >= 0"), "{e}");
        let e = "best".parse::<GuideOrder>().unwrap_err();
        assert!(e.contains("unknown guide order 'best'"), "{e}");
        assert!("q=1".parse::<GuideOrder>().is_err(), "q takes no value");
    }
}
