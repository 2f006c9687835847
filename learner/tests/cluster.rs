//! The docker-compose cluster of `deploy/` under faults: real containers
//! built from this build's binaries, driven with `docker` and observed from
//! the host only (the `Stats` service, the containers' logs, and the run
//! folder read by `cpl-learner log` after the end).
//!
//! Needs a Docker engine and `docker-compose` 1.29 or `docker compose` v2
//! (`CPL_COMPOSE` picks one: `docker-compose` or `docker compose`). With
//! `CPL_SKIP_CLUSTER=1` it passes without running, for machines without
//! Docker; CI never sets it. On failure every container's log is kept
//! under `target/tmp/cluster-logs/<project>/`; the summary of what each
//! step measured is printed either way and kept beside them.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use cpl_common::transport::TransportKind;
use cpl_common::transport::grpc::{GrpcClientOptions, get_stats};
use cpl_common::transport::stats::{ActorInfo, StatsSnapshot};
use cpl_learner::config::TrainConfig;

/// Any single wait: generous, since the machine is shared and the
/// containers share its two cores with the rest of the tests.
const PATIENCE: Duration = Duration::from_secs(180);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn run(cmd: &mut Command) -> Output {
    let shown = format!("{cmd:?}");
    let out = cmd.stdin(Stdio::null()).output().unwrap_or_else(|e| panic!("{shown}: {e}"));
    assert!(
        out.status.success(),
        "{shown} failed ({}):\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn text(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

fn docker(args: &[&str]) -> Output {
    run(Command::new("docker").args(args))
}

/// Small worlds, a short stage 1 and then stage 2 (four agents per
/// episode) on a budget no test reaches, and frequent checkpoints (so log
/// segments retire).
fn config(dir: &Path) -> PathBuf {
    let mut c = TrainConfig::default();
    c.env.size = 10;
    c.env.agents = 4;
    c.env.density_max = 0.2;
    c.env.max_steps = 32;
    c.replay.batch = 8;
    c.replay.team_batch = 2;
    c.replay.seq_len = 8;
    c.replay.burn_in = 4;
    c.replay.warmup_steps = 64;
    c.train.updates_per_step = 0.02;
    c.train.publish_every = 5;
    c.curriculum.stage1_episodes = 20;
    c.curriculum.stage2_episodes = 10_000_000;
    c.curriculum.last_stage = 2;
    // A few seconds apart, so a crash leaves episodes after the last one.
    c.run.checkpoint_every = 40;
    c.run.time_limit_secs = 0;
    c.run.final_eval_worlds = 0;
    let path = dir.join("config.toml");
    std::fs::write(&path, toml::to_string(&c).unwrap()).unwrap();
    path
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A container of the cluster.
#[derive(Clone, Debug)]
struct Container {
    id: String,
    name: String,
}

impl Container {
    /// Docker's default hostname, which starts every actor's name.
    fn hostname(&self) -> &str {
        &self.id[..12]
    }

    fn restarts(&self) -> u64 {
        text(&docker(&["inspect", "-f", "{{.RestartCount}}", &self.id])).parse().unwrap_or(0)
    }
}

/// The cluster, brought down with its volumes and image however the test
/// ends.
struct Cluster {
    project: String,
    compose: Vec<String>,
    env: Vec<(String, String)>,
    image: String,
    url: String,
    logs: PathBuf,
    summary: String,
    started: Instant,
}

impl Cluster {
    fn compose(&self, args: &[&str]) -> Command {
        let mut cmd = Command::new(&self.compose[0]);
        cmd.args(&self.compose[1..]).args(["-p", &self.project, "-f"]).arg(repo().join("deploy/docker-compose.yml"));
        cmd.args(args).envs(self.env.iter().map(|(k, v)| (k, v)));
        cmd
    }

    fn note(&mut self, line: String) {
        let t = self.started.elapsed().as_secs_f64();
        println!("[{t:6.1} s] {line}");
        let _ = writeln!(self.summary, "[{t:6.1} s] {line}");
    }

    fn containers(&self, service: &str) -> Vec<Container> {
        let out = docker(&[
            "ps",
            "-a",
            "--no-trunc",
            "--filter",
            &format!("label=com.docker.compose.project={}", self.project),
            "--filter",
            &format!("label=com.docker.compose.service={service}"),
            "--format",
            "{{.ID}} {{.Names}} {{.Label \"com.docker.compose.container-number\"}}",
        ]);
        let mut found: Vec<(u32, Container)> = text(&out)
            .lines()
            .filter_map(|l| {
                let mut f = l.split_whitespace();
                let (id, name, n) = (f.next()?, f.next()?, f.next()?.parse().ok()?);
                Some((n, Container { id: id.to_string(), name: name.to_string() }))
            })
            .collect();
        found.sort_by_key(|(n, _)| *n);
        found.into_iter().map(|(_, c)| c).collect()
    }

    fn logs_of(&self, c: &Container) -> String {
        let out = Command::new("docker").args(["logs", &c.id]).output().expect("docker logs");
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
    }

    fn learner(&self) -> Container {
        self.containers("learner").into_iter().next().expect("a learner container")
    }

    fn stats(&self) -> Option<StatsSnapshot> {
        let opts = GrpcClientOptions { request_timeout: Duration::from_secs(5), ..Default::default() };
        get_stats(&self.url, &opts).ok()
    }

    /// Polls the stats until `ok` holds; panics with the last snapshot
    /// after [`PATIENCE`].
    fn wait(&self, what: &str, ok: impl Fn(&StatsSnapshot) -> bool) -> (StatsSnapshot, Duration) {
        until(what, |last| {
            let s = self.stats()?;
            if ok(&s) {
                return Some(s);
            }
            *last = format!("last stats: {s:#?}");
            None
        })
    }
}

/// Polls `poll` every 250 ms until it gives a value, and says how long that
/// took; after [`PATIENCE`] panics with what `poll` last wrote of itself.
fn until<T>(what: &str, mut poll: impl FnMut(&mut String) -> Option<T>) -> (T, Duration) {
    let (start, mut last) = (Instant::now(), String::new());
    loop {
        if let Some(v) = poll(&mut last) {
            return (v, start.elapsed());
        }
        if start.elapsed() >= PATIENCE {
            panic!("waited {PATIENCE:?} for {what}; {last}");
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let failed = std::thread::panicking();
        if failed {
            let _ = std::fs::create_dir_all(&self.logs);
            for service in ["learner", "shm-actor", "grpc-actor"] {
                for c in self.containers(service) {
                    let _ = std::fs::write(self.logs.join(format!("{}.log", c.name)), self.logs_of(&c));
                }
            }
            eprintln!("cluster test failed: every container's log is in {}", self.logs.display());
        }
        let _ = std::fs::create_dir_all(&self.logs);
        let _ = std::fs::write(self.logs.join("summary.txt"), &self.summary);
        let _ = self.compose(&["down", "-v", "--remove-orphans", "-t", "5"]).stdout(Stdio::null()).status();
        let _ = Command::new("docker").args(["rmi", "-f", &self.image]).stdout(Stdio::null()).status();
    }
}

fn compose_tool() -> Vec<String> {
    if let Ok(c) = std::env::var("CPL_COMPOSE") {
        return c.split_whitespace().map(String::from).collect();
    }
    let has = |cmd: &mut Command| cmd.stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success());
    if has(Command::new("docker-compose").arg("version")) {
        vec!["docker-compose".into()]
    } else if has(Command::new("docker").args(["compose", "version"])) {
        vec!["docker".into(), "compose".into()]
    } else {
        panic!("the cluster test needs docker-compose or `docker compose` (or CPL_SKIP_CLUSTER=1 to skip it)")
    }
}

fn actors_of<'a>(s: &'a StatsSnapshot, c: &'a Container) -> impl Iterator<Item = &'a ActorInfo> + 'a {
    s.actors.iter().filter(move |a| a.name.starts_with(c.hostname()))
}

fn alive(s: &StatsSnapshot, c: &Container) -> bool {
    actors_of(s, c).any(|a| a.alive)
}

fn alive_by(s: &StatsSnapshot, kind: TransportKind) -> usize {
    s.actors.iter().filter(|a| a.alive && a.transport == Some(kind)).count()
}

#[test]
fn the_compose_cluster_survives_killed_actors_a_restarted_learner_and_a_cut_network() {
    if std::env::var_os("CPL_SKIP_CLUSTER").is_some_and(|v| v == "1") {
        println!("CPL_SKIP_CLUSTER=1: the cluster test did not run");
        return;
    }
    assert!(
        Command::new("docker").args(["info"]).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success()),
        "the cluster test needs a running Docker engine (or CPL_SKIP_CLUSTER=1 to skip it)"
    );
    let compose = compose_tool();
    let pid = std::process::id();
    let project = format!("cpltest{pid}");
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("cluster-{pid}"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let token = tmp.join("token");
    std::fs::write(&token, format!("cluster-test-{pid}-{}", cpl_common::transport::new_incarnation())).unwrap();
    let config = config(&tmp);
    let port = free_port();
    let image = format!("cpl:cluster-test-{pid}");
    let context = tmp.join("context");

    // 1. The image from the binaries this build made, and the cluster up.
    let started = Instant::now();
    let bin_dir = PathBuf::from(env!("CARGO_BIN_EXE_cpl-learner")).parent().unwrap().to_path_buf();
    if !bin_dir.join("cpl-actor").exists() {
        // Built with the workspace; alone (`-p cpl-learner`) it may be missing.
        run(Command::new(env!("CARGO")).args(["build", "-p", "cpl-actor"]).current_dir(repo()));
    }
    let env: Vec<(String, String)> = vec![
        ("CPL_IMAGE".into(), image.clone()),
        ("CPL_CONFIG".into(), config.display().to_string()),
        ("CPL_TOKEN_FILE".into(), token.display().to_string()),
        ("CPL_GRPC_PORT".into(), port.to_string()),
        ("CPL_CONTEXT".into(), context.display().to_string()),
        ("RUST_LOG".into(), "info".into()),
    ];
    let built = run(Command::new(repo().join("deploy/build-images.sh"))
        .arg("--bin-dir")
        .arg(&bin_dir)
        .args(["--tag", &image])
        .envs(env.iter().map(|(k, v)| (k, v))));
    let mut cl = Cluster {
        project,
        compose,
        env,
        image,
        url: format!("http://127.0.0.1:{port}"),
        logs: PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cluster-logs").join(format!("cpltest{pid}")),
        summary: String::new(),
        started,
    };
    cl.note(format!("1. image built in {:.1} s: {}", started.elapsed().as_secs_f64(), text(&built).replace('\n', "; ")));
    let up = Instant::now();
    run(&mut cl.compose(&["up", "-d"]));
    cl.note(format!("1. `{} up -d` returned in {:.1} s", cl.compose.join(" "), up.elapsed().as_secs_f64()));

    // 2. Progress, seen from the host.
    let (s, took) = cl.wait("four actors and 20 episodes", |s| {
        alive_by(s, TransportKind::Shm) == 2 && alive_by(s, TransportKind::Grpc) == 2 && s.episodes >= 20
    });
    cl.note(format!(
        "2. progress from the host after {:.1} s more: stage {}, {} episodes, {} updates, 2 shm + 2 gRPC actors alive",
        took.as_secs_f64(),
        s.stage,
        s.episodes,
        s.updates
    ));

    // 3. One shm actor and one gRPC actor die. `docker kill` with its
    // default SIGKILL counts as a manual stop, which turns the restart
    // policy off; SIGQUIT, which nothing in the binaries handles, kills the
    // process just as abruptly and leaves the policy on.
    let (shm1, grpc1) = (cl.containers("shm-actor")[0].clone(), cl.containers("grpc-actor")[0].clone());
    let before = s.episodes;
    // A new incarnation joins under a new id (incarnations are not published).
    let ids: Vec<u32> = actors_of(&s, &shm1).chain(actors_of(&s, &grpc1)).filter(|a| a.alive).map(|a| a.id).collect();
    docker(&["kill", "-s", "SIGQUIT", &shm1.id, &grpc1.id]);
    let (s, gone) = cl.wait("both killed actors marked gone", |s| {
        s.actors.iter().filter(|a| ids.contains(&a.id)).all(|a| !a.alive)
    });
    let (_, back) = cl.wait("both killed actors back, as new incarnations", |s| {
        [&shm1, &grpc1].iter().all(|c| actors_of(s, c).any(|a| a.alive && !ids.contains(&a.id)))
    });
    let (s2, _) = cl.wait("training to go on", |x| x.episodes > s.episodes);
    let node_gone = cl.logs_of(&cl.learner()).contains("left (its node is gone)");
    cl.note(format!(
        "3. docker kill -s SIGQUIT on {} and {}: marked gone after {:.1} s, rejoined after {:.1} s \
         (restart counts {} and {}); episodes {} -> {}; the learner saw the shm actor's iceoryx2 node die \
         across PID namespaces: {node_gone}",
        shm1.name,
        grpc1.name,
        gone.as_secs_f64(),
        (gone + back).as_secs_f64(),
        shm1.restarts(),
        grpc1.restarts(),
        before,
        s2.episodes
    ));
    assert!(shm1.restarts() >= 1 && grpc1.restarts() >= 1, "the restart policy brought them back");
    assert!(node_gone, "the learner should see a killed shm actor's node die, not only go silent");

    // 4. The learner restarts (a: `docker restart`, which stops it with
    // SIGTERM and so a final checkpoint; b: a crash, which the restart
    // policy answers). Each time it resumes from its checkpoint and replay
    // log, and every actor comes back by itself.
    for (step, crash) in [("4a", false), ("4b", true)] {
        let s = cl.wait("progress before the restart", |x| x.episodes > 0).0;
        let learner = cl.learner();
        let resumes_before = cl.logs_of(&learner).matches("resumed").count();
        let t = Instant::now();
        if crash {
            docker(&["kill", "-s", "SIGQUIT", &learner.id]);
        } else {
            docker(&["restart", "-t", "60", &learner.id]);
        }
        until("the learner to resume", |_| (cl.logs_of(&learner).matches("resumed").count() > resumes_before).then_some(()));
        let (r, _) = cl.wait("the restarted learner to answer", |_| true);
        let (_, all_back) = cl.wait("all four actors on the restarted learner, and progress", |x| {
            alive_by(x, TransportKind::Shm) == 2 && alive_by(x, TransportKind::Grpc) == 2 && x.episodes > r.episodes
        });
        let log = cl.logs_of(&cl.learner());
        let resumed = log.lines().rfind(|l| l.contains("resumed")).unwrap_or("").to_string();
        let from_log: u64 =
            resumed.split("from_log=").nth(1).and_then(|v| v.split_whitespace().next()?.parse().ok()).unwrap_or(0);
        cl.note(format!(
            "{step}. {} of the learner: resumed and answering after {:.1} s, all four actors back {:.1} s after that \
             (restart count {}); before: {} episodes, {} updates, {} acknowledged; resumed at {} episodes, {} \
             updates, {} acknowledged, {from_log} episodes replayed from the log",
            if crash { "docker kill -s SIGQUIT (a crash)" } else { "docker restart" },
            (t.elapsed() - all_back).as_secs_f64(),
            all_back.as_secs_f64(),
            learner.restarts(),
            s.episodes,
            s.updates,
            s.acknowledged,
            r.episodes,
            r.updates,
            r.acknowledged,
        ));
        assert_eq!(log.matches("resumed").count(), resumes_before + 1, "the learner's log says it resumed");
        assert!(r.updates > 0 && r.episodes > 0, "resumed, not started over: {s:?} then {r:?}");
        if crash {
            // Acknowledged after the last checkpoint: only the log has them.
            assert!(from_log > 0, "a crash between checkpoints leaves episodes that only the replay log holds");
        } else {
            assert!(r.updates >= s.updates && r.acknowledged >= s.acknowledged, "{s:?} then {r:?}");
        }
    }

    // 5. One gRPC actor is cut off from the network, then let back.
    let grpc2 = cl.containers("grpc-actor")[1].clone();
    let network = format!("{}_default", cl.project);
    let cut = Instant::now();
    docker(&["network", "disconnect", &network, &grpc2.id]);
    let (_, gone) = cl.wait("the cut-off actor marked gone", |s| !alive(s, &grpc2));
    docker(&["network", "connect", &network, &grpc2.id]);
    let (s, back) = cl.wait("the cut-off actor back", |s| alive(s, &grpc2));
    cl.note(format!(
        "5. docker network disconnect of {}: marked gone after {:.1} s; after reconnecting, alive again in \
         {:.1} s ({:.1} s in all; {} actors alive)",
        grpc2.name,
        gone.as_secs_f64(),
        back.as_secs_f64(),
        cut.elapsed().as_secs_f64(),
        s.actors.iter().filter(|a| a.alive).count()
    ));

    // 6. Nothing acknowledged was lost: the actors stop, then the learner
    // (its final checkpoint), and the replay log is read from its volume.
    run(&mut cl.compose(&["stop", "-t", "30", "shm-actor", "grpc-actor"]));
    std::thread::sleep(Duration::from_secs(1));
    let fin = cl.stats().expect("stats after the actors stopped");
    run(&mut cl.compose(&["stop", "-t", "60", "learner"]));
    let report = run(&mut cl.compose(&[
        "run",
        "--rm",
        "--no-deps",
        "-T",
        "learner",
        "cpl-learner",
        "log",
        "--run=/var/lib/cpl/run",
        "--json",
    ]));
    let report: serde_json::Value = serde_json::from_str(&text(&report)).expect("cpl-learner log --json");
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("not a count: {v} in {report}"));
    let (total, on_disk, retired, dups) = (
        n(&report["log"]["total_records"]),
        n(&report["log"]["records"]),
        n(&report["log"]["retired_records"]),
        n(&report["log"]["duplicates"]),
    );
    let (ckpt_ack, ckpt_episodes) = (n(&report["checkpoint"]["acknowledged"]), n(&report["checkpoint"]["episodes"]));
    cl.note(format!(
        "6. acknowledged to actors over the run: {} (stats, actors stopped), {ckpt_ack} (final checkpoint); \
         replay log: {total} records ({on_disk} on disk, {retired} in retired segments), {dups} duplicates; \
         {} more in the log than counted (acknowledged by the crashed session after its last checkpoint); \
         {ckpt_episodes} episodes trained on",
        fin.acknowledged,
        total.saturating_sub(fin.acknowledged)
    ));
    assert_eq!(ckpt_ack, fin.acknowledged, "the final checkpoint keeps the acknowledged count");
    assert!(total >= fin.acknowledged, "every acknowledged episode is in the replay log");
    assert_eq!(dups, 0, "no episode is logged twice");
    assert!(retired > 0, "checkpoints retired log segments, and the tally kept their records");
    cl.note(format!("done in {:.1} s", cl.started.elapsed().as_secs_f64()));
}
