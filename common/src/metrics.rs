//! Episode metrics of Table II and their means over a set of episodes.
//!
//! - CA: agent collisions (agents stopped by another agent, per step).
//! - CO: obstacle collisions (illegal moves taken anyway).
//! - SR: the share of episodes in which all agents stood on their goals
//!   before the step cap.
//! - MS: makespan, the steps until success, or the cap on failure.
//! - CR: CA / MS.
//! - TM: total moves, the executed moves that are not a stay.

/// The metrics of one finished episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct EpisodeMetrics {
    pub agents: u32,
    pub ca: u32,
    pub co: u32,
    pub success: bool,
    pub makespan: u32,
    pub tm: u32,
}

impl EpisodeMetrics {
    /// Collision rate CA / MS (0 for an episode of length 0).
    pub fn cr(&self) -> f64 {
        if self.makespan == 0 { 0.0 } else { self.ca as f64 / self.makespan as f64 }
    }
}

/// Means of the metrics over a set of episodes; SR in percent.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct MetricMeans {
    pub episodes: usize,
    pub ca: f64,
    pub co: f64,
    pub sr: f64,
    pub ms: f64,
    pub cr: f64,
    pub tm: f64,
}

impl MetricMeans {
    pub fn of<'a>(episodes: impl IntoIterator<Item = &'a EpisodeMetrics>) -> MetricMeans {
        let mut m = MetricMeans::default();
        for e in episodes {
            m.episodes += 1;
            m.ca += e.ca as f64;
            m.co += e.co as f64;
            m.sr += e.success as u32 as f64;
            m.ms += e.makespan as f64;
            m.cr += e.cr();
            m.tm += e.tm as f64;
        }
        if m.episodes > 0 {
            let n = m.episodes as f64;
            m.ca /= n;
            m.co /= n;
            m.sr *= 100.0 / n;
            m.ms /= n;
            m.cr /= n;
            m.tm /= n;
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_and_rates() {
        let a = EpisodeMetrics { agents: 2, ca: 4, co: 1, success: true, makespan: 20, tm: 30 };
        let b = EpisodeMetrics { agents: 2, ca: 0, co: 0, success: false, makespan: 256, tm: 10 };
        assert_eq!(a.cr(), 0.2);
        assert_eq!(EpisodeMetrics { makespan: 0, ..a }.cr(), 0.0);
        let m = MetricMeans::of([&a, &b]);
        assert_eq!(m.episodes, 2);
        assert_eq!(m.ca, 2.0);
        assert_eq!(m.co, 0.5);
        assert_eq!(m.sr, 50.0);
        assert_eq!(m.ms, 138.0);
        assert_eq!(m.cr, 0.1);
        assert_eq!(m.tm, 20.0);
        assert_eq!(MetricMeans::of([]), MetricMeans::default());
    }
}
