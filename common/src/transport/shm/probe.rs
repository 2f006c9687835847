//! A look at a run's services from a child process before this one maps
//! them. iceoryx2 trusts the shared memory it maps: a service whose
//! dynamic segment (`/dev/shm/iox2_<hash>_<id>.dynamic`) holds garbage
//! crashes whoever opens it (SIGSEGV), and iceoryx2's own checks read only
//! the static config ([`open_repairing`](super::open_repairing) handles a
//! damaged one). So the learner and every actor first start their own
//! executable as a probe ([`PROBE_ENV`]) that cleans up dead nodes and
//! opens each of the run's services; if the probe crashes, the services'
//! files (static configs and dynamic segments) are removed and named in a
//! warning, and the caller creates or waits for them anew.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use super::{Names, ShmError, create_node, iox_config, scan_nodes, static_config_file};

/// Set to a run's name, this variable makes a binary that calls
/// [`probe_main`] a probe of that run's services.
pub const PROBE_ENV: &str = "CPL_SHM_PROBE";

/// A probe opens a handful of services in milliseconds. One still running
/// after this is killed and the caller goes on unprobed: a hang may be a
/// damaged lock, but it may also be a machine too busy (64 actors starting
/// at once on two cores), and removing a live run's files would cut its
/// learner off from every new actor.
const PATIENCE: Duration = Duration::from_secs(30);

/// The run's services, as the learner creates them.
fn services(names: &Names) -> [(&ServiceName, MessagingPattern); 5] {
    [
        (&names.join, MessagingPattern::RequestResponse),
        (&names.episodes, MessagingPattern::RequestResponse),
        (&names.heartbeat, MessagingPattern::RequestResponse),
        (&names.weights, MessagingPattern::PublishSubscribe),
        (&names.learner_wake, MessagingPattern::Event),
    ]
}

/// Set by [`probe_main`]: this process's executable answers as a probe.
static ANSWERS: AtomicBool = AtomicBool::new(false);

/// The first thing a binary that uses this transport does in `main`: in a
/// process started as a probe, probes and exits (0 whatever it found, since
/// only a crash means damage); otherwise notes that this
/// executable can be a probe ([`own_probe`]) and returns at once.
pub fn probe_main() {
    let Ok(run) = std::env::var(PROBE_ENV) else {
        ANSWERS.store(true, Ordering::Relaxed);
        return;
    };
    if let Err(e) = probe(&run) {
        eprintln!("shm probe of run {run:?}: {e}");
    }
    std::process::exit(0);
}

/// This process's executable, if it called [`probe_main`] (so a copy of
/// it started with [`PROBE_ENV`] probes instead of doing its usual work):
/// the probe for [`ShmConfig::probe`](super::ShmConfig::probe). `None` in
/// a test binary, which would run its tests instead.
pub fn own_probe() -> Option<PathBuf> {
    ANSWERS.load(Ordering::Relaxed).then(std::env::current_exe).and_then(Result::ok)
}

/// Does what the caller is about to do: removes dead nodes' resources,
/// then opens (never creates) each service and reads its dynamic config.
fn probe(run: &str) -> Result<(), ShmError> {
    let names = Names::new(run)?;
    scan_nodes();
    let node = create_node(&names, "cpl-probe")?;
    for (name, pattern) in services(&names) {
        let builder = node.service_builder(name);
        // A service that is not there, or whose static config iceoryx2
        // refuses, is for the caller to create or repair.
        match pattern {
            MessagingPattern::RequestResponse => {
                if let Ok(s) = builder.request_response::<[u8], [u8]>().open() {
                    let d = s.dynamic_config();
                    std::hint::black_box((d.number_of_servers(), d.number_of_clients()));
                }
            }
            MessagingPattern::PublishSubscribe => {
                if let Ok(s) = builder.publish_subscribe::<[u8]>().open() {
                    let d = s.dynamic_config();
                    std::hint::black_box((d.number_of_publishers(), d.number_of_subscribers()));
                }
            }
            _ => {
                if let Ok(s) = builder.event().open() {
                    let d = s.dynamic_config();
                    std::hint::black_box((d.number_of_listeners(), d.number_of_notifiers()));
                }
            }
        }
    }
    Ok(())
}

/// Runs `exe` as a probe of run `run`'s services. If it crashes, removes
/// the services' files and returns them, with those the crashed probe
/// removed itself (empty if the probe ended well).
/// An `exe` that cannot be started, or a probe that hangs, is warned about
/// and the caller goes on unprobed.
pub fn probe_and_repair(exe: &Path, run: &str) -> Result<Vec<PathBuf>, ShmError> {
    let names = Names::new(run)?;
    // Named before the probe runs, with their inodes: a probe that panics
    // may remove some of them itself as it unwinds, and a learner may make
    // the services anew meanwhile (its files are then not the damaged ones).
    let files: Vec<(PathBuf, u64)> = services(&names)
        .into_iter()
        .flat_map(|(name, pattern)| {
            let file = static_config_file(name, pattern);
            dynamic_segment_of(&file).into_iter().chain([file])
        })
        .filter_map(|p| inode(&p).map(|i| (p, i)))
        .collect();
    let spawned = Command::new(exe)
        .env(PROBE_ENV, run)
        .env("IOX2_LOG_LEVEL", "Fatal")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn();
    let mut child = match spawned {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!("shm: could not start {} as a probe of run {run}'s services: {e}", exe.display());
            return Ok(Vec::new());
        }
    };
    let deadline = Instant::now() + PATIENCE;
    let ended = loop {
        match child.try_wait() {
            Ok(Some(status)) if status.success() => return Ok(Vec::new()),
            Ok(Some(status)) => break format!("it ended with {status}"),
            Ok(None) if Instant::now() >= deadline => {
                let _ = child.kill();
                let _ = child.wait();
                tracing::warn!("shm: the probe of run {run}'s services did not end in {PATIENCE:?}; going on unprobed");
                return Ok(Vec::new());
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => {
                tracing::warn!("shm: the probe of run {run}'s services could not be waited for: {e}");
                return Ok(Vec::new());
            }
        }
    };
    let (mut removed, mut gone) = (Vec::new(), Vec::new());
    for (path, before) in files {
        match inode(&path) {
            None => gone.push(path),
            // Made anew since (by a learner starting beside this process).
            Some(now) if now != before => {}
            Some(_) => match std::fs::remove_file(&path) {
                Ok(()) => removed.push(path),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => gone.push(path),
                Err(e) => tracing::error!("shm: damaged service file {} cannot be removed: {e}", path.display()),
            },
        }
    }
    let list = |paths: &[PathBuf]| paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ");
    let mut what = if removed.is_empty() { "removed nothing".to_string() } else { format!("removed {}", list(&removed)) };
    if !gone.is_empty() {
        what += &format!("; the probe's own clean-up removed {}", list(&gone));
    }
    tracing::warn!("shm: run {run}'s services are damaged (a probe that opened them crashed: {ended}): {what}");
    removed.extend(gone);
    Ok(removed)
}

fn inode(path: &Path) -> Option<u64> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).ok().map(|m| m.ino())
}

/// The dynamic segment of run `run`'s service `service` (as in
/// [`service_file`](super::service_file)), if its static config names one
/// that exists. For tests that damage it.
pub fn dynamic_segment(run: &str, service: &str, pattern: MessagingPattern) -> Result<Option<PathBuf>, ShmError> {
    Ok(dynamic_segment_of(&super::service_file(run, service, pattern)?))
}

/// The dynamic segment the static config `file` names: iceoryx2 calls it
/// `<prefix><hash>_<id><suffix>` in `/dev/shm`, `id` being the unique
/// service id (`unique_value << 64 | payload_value`).
fn dynamic_segment_of(file: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(file).ok()?;
    let field = |key: &str| -> Option<u128> {
        let section = text.split("[unique_service_id]").nth(1)?;
        let line = section.lines().find(|l| l.trim_start().starts_with(key))?;
        line.split('=').nth(1)?.trim().parse().ok()
    };
    let id = (field("unique_value")? << 64) | field("payload_value")?;
    let cfg = iox_config();
    let (prefix, suffix) = (cfg.global.prefix.to_string(), cfg.global.service.dynamic_config_storage_suffix.to_string());
    let tail = format!("_{id}{suffix}");
    std::fs::read_dir("/dev/shm").ok()?.flatten().map(|e| e.path()).find(|p| {
        p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(&prefix) && n.ends_with(&tail))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dynamic_segment_is_found_from_the_static_config() {
        let run = format!("probe-unit-{}", std::process::id());
        let names = Names::new(&run).unwrap();
        let node = create_node(&names, "probe-unit").unwrap();
        let _service = node.service_builder(&names.weights).publish_subscribe::<[u8]>().create().unwrap();
        let segment = dynamic_segment(&run, "weights", MessagingPattern::PublishSubscribe).unwrap();
        let segment = segment.expect("the live service's dynamic segment");
        assert!(segment.exists(), "{}", segment.display());
        assert_eq!(dynamic_segment(&run, "join", MessagingPattern::RequestResponse).unwrap(), None);
    }
}
