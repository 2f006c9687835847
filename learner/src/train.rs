//! The training loop: take episodes in, keep `train.updates_per_step`
//! updates per environment step, broadcast weights, checkpoint, until the
//! curriculum ends or a time limit passes; the limits and the banner it
//! starts with. It never asks where an episode came from ([`Acting`] hides
//! whether actors are threads, processes over shared memory or gRPC,
//! remote peers, or played in this thread in lock-step); what it drives is
//! the [`Run`](crate::run).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use cpl_common::transport::Shutdown;

pub use crate::run::{Start, checkpoint_path, stage_snapshot_path};
use crate::progress;
use crate::run::Run;
use crate::run_dir::Progress;
use crate::sources::{Acting, Mode};
use crate::config::TrainConfig;

/// What a finished (or stopped) run reports.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    pub progress: Progress,
    pub stage: u8,
    pub finished: bool,
    pub checkpoint: PathBuf,
}

/// How `train` runs, besides its config.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    pub start: Start,
    /// Where the actors come from.
    pub mode: Mode,
    /// Wall-clock limit of this invocation (the config's
    /// `run.time_limit_secs` is the run's total over all sessions).
    pub session_limit: Option<Duration>,
}

/// Trains per `cfg` until the curriculum ends, the time limit passes or
/// `shutdown` is triggered. Always leaves a checkpoint behind.
pub fn train(cfg: TrainConfig, opts: &TrainOptions, shutdown: Shutdown) -> Result<TrainSummary> {
    let mut run = Run::open(cfg, opts.start)?;
    if run.curriculum.finished() {
        tracing::info!("the run has finished its curriculum: nothing to do");
        let checkpoint = run.checkpoint()?;
        return Ok(TrainSummary { progress: run.progress.clone(), stage: run.curriculum.stage(), finished: true, checkpoint });
    }
    let mut acting = Acting::start(run.acting_start(), &opts.mode, shutdown.clone())?;
    let limits = Limits::new(&run, opts.session_limit);
    tracing::info!("{}", banner(&run, opts, &limits));
    let mut last_log = Instant::now();
    let mut last_checkpoint = run.progress.updates;
    let result = (|| -> Result<()> {
        acting.publish(run.weights()?)?;
        while !run.curriculum.finished() && !shutdown.is_triggered() {
            if let Some(which) = limits.reached(&run) {
                tracing::info!("time limit reached: {which}");
                break;
            }
            acting.tick(|| run.loop_stats())?;
            let (stage, done, budget) = run.stage_progress();
            progress::show(stage, done, budget, || {
                let left = limits.left(&run).map_or(String::new(), |s| format!("  {} left", clock(s)));
                format!("success {:.2}  updates {}{left}", run.success_rate(), run.progress.updates)
            });
            // Progress every 10 s, whether the loop is updating or collecting.
            if last_log.elapsed() >= Duration::from_secs(10) {
                last_log = Instant::now();
                tracing::info!(
                    stage,
                    stage_episodes = format!("{done}/{budget}"),
                    episodes = run.progress.episodes,
                    success = format!("{:.2}", run.success_rate()),
                    updates = run.progress.updates,
                    loss = format!("{:.4}", run.last.loss),
                    q = format!("{:.2}", run.last.q_mean),
                    updates_per_s = format!("{:.1}", run.progress.updates as f64 / run.seconds().max(1e-9)),
                    run_time = clock(run.seconds()),
                    time_left = limits.left(&run).map_or("no limit".to_string(), clock),
                    "training"
                );
                // Counted only where the penalty is on and the team has company.
                if run.charged.1 > 0 {
                    let (charged, episodes) = run.charged;
                    let per_episode = format!("{:.2}", charged as f64 / episodes as f64);
                    tracing::info!(charged, episodes, per_episode, "blocking penalty, this invocation");
                }
            }
            if run.owed() {
                run.update()?;
                if run.progress.updates % run.cfg.train.publish_every == 0 {
                    acting.publish(run.weights()?)?;
                }
                if run.progress.updates - last_checkpoint >= run.cfg.run.checkpoint_every {
                    checkpoint(&mut run, &acting)?;
                    last_checkpoint = run.progress.updates;
                }
                continue;
            }
            let next = match run.next_pending() {
                Some(a) => Some(a),
                None => acting.next_episode()?,
            };
            if let Some(arrival) = next
                && run.arrive(arrival)?
            {
                acting.publish(run.weights()?)?;
            }
        }
        Ok(())
    })();
    progress::finish();
    acting.tick(|| run.loop_stats())?;
    let stopped = acting.stop();
    // Checkpoint even after an error: whatever was learned is kept.
    let path = checkpoint(&mut run, &acting)?;
    result?;
    stopped?;
    Ok(TrainSummary {
        progress: run.progress.clone(),
        stage: run.curriculum.stage(),
        finished: run.curriculum.finished(),
        checkpoint: path,
    })
}

/// The run's two clocks: its total over all sessions (`run.time_limit_secs`)
/// and this invocation's (`--time-limit`).
struct Limits {
    total: Option<f64>,
    session: Option<(Instant, f64)>,
}

impl Limits {
    fn new(run: &Run, session: Option<Duration>) -> Limits {
        let total = (run.cfg.run.time_limit_secs > 0).then_some(run.cfg.run.time_limit_secs as f64);
        Limits { total, session: session.map(|d| (Instant::now(), d.as_secs_f64())) }
    }

    /// Seconds until the first limit, if any.
    fn left(&self, run: &Run) -> Option<f64> {
        let total = self.total.map(|t| t - run.seconds());
        let session = self.session.map(|(t0, d)| d - t0.elapsed().as_secs_f64());
        total.into_iter().chain(session).reduce(f64::min).map(|s| s.max(0.0))
    }

    /// Which limit has passed, if one has.
    fn reached(&self, run: &Run) -> Option<String> {
        if let Some((t0, d)) = self.session
            && t0.elapsed().as_secs_f64() >= d
        {
            return Some(format!("this invocation's {d:.0} s (--time-limit)"));
        }
        match self.total {
            Some(t) if run.seconds() >= t => Some(format!("the run's total of {t:.0} s (run.time_limit_secs)")),
            _ => None,
        }
    }
}

/// `h:mm:ss`.
fn clock(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// What `train` says when it starts: the folder, fresh or resumed, the
/// stages' budgets and the time limits.
fn banner(run: &Run, opts: &TrainOptions, limits: &Limits) -> String {
    let c = &run.cfg.curriculum;
    let how = if run.progress.episodes > 0 || run.progress.updates > 0 {
        format!(
            "resuming the run in {} at stage {}, {} episodes, {} updates, {} of training",
            run.dir.root.display(),
            run.curriculum.stage(),
            run.progress.episodes,
            run.progress.updates,
            clock(run.seconds())
        )
    } else {
        format!("a new run in {}", run.dir.root.display())
    };
    let stages: Vec<String> = (c.start_stage..=c.last_stage)
        .map(|s| {
            let budget = c.budget(s);
            let early = if s < 3 && c.success_threshold > 0.0 {
                format!(" (or success {:.2} over {})", c.success_threshold, c.success_window)
            } else {
                String::new()
            };
            format!("stage {s}: {budget} episodes{early}")
        })
        .collect();
    let total = match limits.total {
        Some(t) => format!("the run's total {} ({} used)", clock(t), clock(run.seconds())),
        None => "no total limit".into(),
    };
    let session = opts.session_limit.map_or("no limit on this invocation".into(), |d| {
        format!("this invocation {}", clock(d.as_secs_f64()))
    });
    format!(
        "{how}\n  env: {}x{} worlds, density {}-{}, {} agents; model fc {} lstm {}; seed {}\n  {}\n  time: {session}; {total}",
        run.cfg.env.size,
        run.cfg.env.size,
        run.cfg.env.density_min,
        run.cfg.env.density_max,
        run.cfg.env.agents,
        run.cfg.model.fc,
        run.cfg.model.lstm,
        run.cfg.train.seed,
        stages.join(", "),
    )
}

fn checkpoint(run: &mut Run, acting: &Acting) -> Result<PathBuf> {
    if let Some(n) = acting.acknowledged() {
        run.progress.acknowledged = n;
    }
    let path = run.checkpoint()?;
    acting.checkpointed(run.log_consumed)?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::tests::config;

    #[test]
    fn lock_step_runs_repeat_exactly() {
        let run = |name: &str| {
            let mut cfg = config(name);
            cfg.run.lockstep = true;
            cfg.run.actors = 2;
            cfg.curriculum.stage3_episodes = 4;
            cfg.train.updates_per_step = 0.5;
            let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
            let bytes = std::fs::read(&summary.checkpoint).unwrap();
            (summary, bytes)
        };
        let (a, bytes_a) = run("lockstep-a");
        let (b, bytes_b) = run("lockstep-b");
        assert!(a.finished && a.stage == 3, "{a:?}");
        assert!(a.progress.updates >= 10, "the runs must train to show anything: {a:?}");
        let counters = |p: &Progress| (p.episodes, p.env_steps, p.updates, p.weights_version);
        assert_eq!(counters(&a.progress), counters(&b.progress));
        assert!(bytes_a == bytes_b, "same seed, same networks, same Adam state");
    }
}
