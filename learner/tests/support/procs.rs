//! The learner and its actors as real processes, for the tests that run
//! `cpl-learner serve` and `cpl-actor run` and watch them from outside
//! (the `Stats` service, the run folder, the exit codes): a config of tiny
//! worlds, a child process killed when the test ends, the stats polled
//! until something holds, the replay log read back.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cpl_common::transport::grpc::{GrpcClientOptions, get_stats};
use cpl_common::transport::stats::{ActorInfo, StatsSnapshot};
use cpl_common::transport::{Envelope, LogMark};
use cpl_learner::config::TrainConfig;

/// Generous: only a hang should hit it (the machine is shared and slow).
pub const PATIENCE: Duration = Duration::from_secs(90);

/// Tiny worlds, stage 1 only, frequent checkpoints: a run that keeps
/// going for as long as a test needs.
pub fn config(root: &Path) -> PathBuf {
    config_with(root, |_| {})
}

/// [`config`] with `adjust` applied.
pub fn config_with(root: &Path, adjust: impl FnOnce(&mut TrainConfig)) -> PathBuf {
    let mut c = TrainConfig::default();
    c.env.size = 8;
    c.env.agents = 2;
    c.env.max_steps = 16;
    c.replay.batch = 4;
    c.replay.seq_len = 4;
    c.replay.burn_in = 2;
    c.replay.warmup_steps = 32;
    c.train.updates_per_step = 0.05;
    c.train.publish_every = 2;
    c.curriculum.stage1_episodes = 1_000_000;
    c.curriculum.last_stage = 1;
    c.run.out_dir = root.join("run");
    c.run.checkpoint_every = 5;
    c.run.time_limit_secs = 0;
    c.run.final_eval_worlds = 0;
    c.transport.actor_timeout_secs = 2.0;
    adjust(&mut c);
    let path = root.join("config.toml");
    std::fs::write(&path, toml::to_string(&c).unwrap()).unwrap();
    path
}

/// One of the package's binaries (`cpl-learner`, `cpl-actor`).
pub fn bin(name: &str) -> PathBuf {
    let learner = PathBuf::from(env!("CARGO_BIN_EXE_cpl-learner"));
    learner.with_file_name(name)
}

/// A child process killed when the test ends, its stderr kept in a file.
pub struct Proc {
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn start(exe: &str, args: &[&str], log: PathBuf, envs: &[(&str, &str)]) -> Proc {
        let err = std::fs::File::create(&log).unwrap();
        let mut cmd = Command::new(bin(exe));
        cmd.args(args).stdout(Stdio::null()).stderr(err).env("RUST_LOG", "info");
        for (k, v) in envs {
            cmd.env(k, v);
        }
        Proc { child: cmd.spawn().unwrap(), log }
    }

    /// SIGKILL, and waits for it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits for the process to end by itself.
    pub fn wait(&mut self) -> std::process::ExitStatus {
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(Instant::now() < deadline, "{} did not exit; its log:\n{}", self.log.display(), self.log());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Whether it is still running.
    pub fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Its resident set (`VmRSS` in `/proc/<pid>/status`), in bytes.
    pub fn rss_bytes(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).expect("a VmRSS line");
        let kb: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
        kb * 1024
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// `cpl-learner serve` on a free port (and iceoryx2 under `shm`, if
/// given); returns it with its URL once it listens.
pub fn serve(root: &Path, extra: &[&str], envs: &[(&str, &str)], session: &str) -> (Proc, String) {
    serve_config(root, &config(root), extra, envs, session)
}

/// [`serve`] with the config file `cfg`.
pub fn serve_config(root: &Path, cfg: &Path, extra: &[&str], envs: &[(&str, &str)], session: &str) -> (Proc, String) {
    let url_file = root.join("run").join("learner.url");
    let _ = std::fs::remove_file(&url_file);
    let mut args = vec!["serve", "--config", cfg.to_str().unwrap(), "--grpc", "127.0.0.1:0"];
    args.extend_from_slice(extra);
    let learner = Proc::start("cpl-learner", &args, root.join(format!("learner-{session}.log")), envs);
    let deadline = Instant::now() + PATIENCE;
    let url = loop {
        if let Ok(u) = std::fs::read_to_string(&url_file) {
            break u.trim().to_string();
        }
        assert!(Instant::now() < deadline, "the learner never listened; its log:\n{}", learner.log());
        std::thread::sleep(Duration::from_millis(50));
    };
    (learner, url)
}

/// `cpl-actor run --name name` with `target` (`--shm NAME` or `--learner URL`).
pub fn actor(root: &Path, name: &str, target: &[&str], envs: &[(&str, &str)]) -> Proc {
    let mut args = vec!["run", "--name", name];
    args.extend_from_slice(target);
    Proc::start("cpl-actor", &args, root.join(format!("{name}.log")), envs)
}

pub fn stats(url: &str) -> StatsSnapshot {
    get_stats(url, &GrpcClientOptions::default()).expect("stats answer")
}

/// Polls `cond` on the stats until it holds.
pub fn wait_for(url: &str, what: &str, learner: &Proc, cond: impl FnMut(&StatsSnapshot) -> bool) -> StatsSnapshot {
    wait_for_within(PATIENCE, url, what, learner, cond)
}

/// [`wait_for`], giving up after `patience`.
pub fn wait_for_within(
    patience: Duration,
    url: &str,
    what: &str,
    learner: &Proc,
    mut cond: impl FnMut(&StatsSnapshot) -> bool,
) -> StatsSnapshot {
    let deadline = Instant::now() + patience;
    loop {
        if let Ok(s) = get_stats(url, &GrpcClientOptions::default())
            && cond(&s)
        {
            return s;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}; learner log:\n{}", learner.log());
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The newest row of the actor called `name`.
pub fn actor_named<'a>(s: &'a StatsSnapshot, name: &str) -> Option<&'a ActorInfo> {
    s.actors.iter().rev().find(|a| a.name == name)
}

/// Episodes accepted over every transport, this session.
pub fn accepted(s: &StatsSnapshot) -> u64 {
    s.transports.iter().map(|t| t.episodes).sum()
}

/// Every episode in the run's replay log (the segments on disk).
pub fn logged(root: &Path) -> Vec<Envelope> {
    let dir = root.join("run").join("replay-log");
    cpl_learner::replay_log::read_after(&dir, LogMark::default()).unwrap().into_iter().map(|r| r.0).collect()
}

/// The iceoryx2 run name of a test: unique on the host.
pub fn shm_name(test: &str) -> String {
    format!("t{}-{test}", std::process::id())
}

/// A small runtime for a test's own gRPC calls.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}
