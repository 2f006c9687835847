//! `cpl-learner stats`: a learner's stats as a readable table.

use std::fmt::Write as _;

use std::io::IsTerminal;
use std::time::Duration;

use anyhow::{Context, Result};
use cpl_common::transport::Shutdown;
use cpl_common::transport::grpc::{GrpcClientOptions, get_stats, watch_stats};
use cpl_common::transport::stats::StatsSnapshot;

/// The snapshot as a few aligned blocks of text.
pub fn format_stats(s: &StatsSnapshot) -> String {
    let mut out = String::new();
    let state = if s.finished { "finished".to_string() } else { format!("stage {}", s.stage) };
    let _ = writeln!(out, "run {}: {state}, {:.0} s of training", s.run, s.run_seconds);
    let _ = writeln!(
        out,
        "episodes {}   env steps {}   updates {} ({:.2}/s)   weights v{}",
        s.episodes, s.env_steps, s.updates, s.updates_per_sec, s.weights_version
    );
    let _ = writeln!(
        out,
        "success {:.1} % over {} episodes   loss {:.4}   mean Q {:.3}",
        100.0 * s.success_rate,
        s.success_window,
        s.loss,
        s.q_mean
    );
    let _ = writeln!(
        out,
        "replay {} episodes, {:.1} MB   acknowledged to actors {}",
        s.replay_episodes,
        s.replay_bytes as f64 / 1e6,
        s.acknowledged
    );
    if !s.transports.is_empty() {
        let _ = writeln!(out, "\n{:<12} {:>10} {:>10} {:>10} {:>8}", "transport", "episodes", "MB", "ep/s", "MB/s");
        for t in &s.transports {
            let kind = t.kind.map_or("?", |k| k.name());
            let _ = writeln!(
                out,
                "{kind:<12} {:>10} {:>10.1} {:>10.2} {:>8.3}",
                t.episodes,
                t.bytes as f64 / 1e6,
                t.episodes_per_sec,
                t.mb_per_sec
            );
        }
    }
    let rejected: Vec<String> =
        s.rejected.iter().filter(|(_, n)| *n > 0).map(|(r, n)| format!("{} {n}", r.name())).collect();
    let _ = writeln!(out, "\nrejected: {}", if rejected.is_empty() { "none".into() } else { rejected.join(", ") });
    if s.policy_lag.iter().any(|b| b.count > 0) {
        let lag: Vec<String> = s
            .policy_lag
            .iter()
            .map(|b| {
                let bound = if b.max_lag == u64::MAX { "more".to_string() } else { format!("<={}", b.max_lag) };
                format!("{bound}: {}", b.count)
            })
            .collect();
        let _ = writeln!(out, "policy lag (versions): {}", lag.join("  "));
    }
    if !s.actors.is_empty() {
        let _ = writeln!(
            out,
            "\n{:>4} {:<24} {:<11} {:<6} {:>9} {:>9} {:>7} {:>8}",
            "id", "actor", "transport", "state", "seen ago", "episodes", "ep/s", "playing"
        );
        for a in &s.actors {
            let _ = writeln!(
                out,
                "{:>4} {:<24} {:<11} {:<6} {:>8.1}s {:>9} {:>7.2} {:>8}",
                a.id,
                a.name,
                a.transport.map_or("?", |k| k.name()),
                if a.alive { "alive" } else { "gone" },
                a.last_seen_secs_ago,
                a.episodes,
                a.episodes_per_sec,
                format!("v{}", a.playing_version)
            );
        }
    }
    out
}

/// Prints the stats of the learner at `url` once, or (`watch`) every
/// two seconds until interrupted.
pub fn print(url: &str, watch: bool, opts: &GrpcClientOptions) -> Result<()> {
    let url = if url.contains("://") { url.to_string() } else { format!("http://{url}") };
    if !watch {
        let s = get_stats(&url, opts).with_context(|| format!("asking {url} for stats"))?;
        print!("{}", format_stats(&s));
        return Ok(());
    }
    let shutdown = Shutdown::new();
    shutdown.on_signals()?;
    let colour = std::io::stdout().is_terminal();
    watch_stats(&url, opts, Duration::from_secs(2), &shutdown, |s| {
        if colour {
            // Clear the screen and home the cursor: a live view.
            print!("\x1b[2J\x1b[H");
        } else {
            println!("---");
        }
        print!("{}", format_stats(&s));
        true
    })
    .with_context(|| format!("watching {url}"))?;
    Ok(())
}
