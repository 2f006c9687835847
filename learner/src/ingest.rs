//! The learner's intake, shared by every transport (DESIGN invariant 3):
//! it admits actors, judges each episode (well-formed, for this run, not
//! too old, not seen before), appends the accepted ones to the replay log
//! and flushes it, and only then lets the acknowledgement go and the
//! episode into the training loop's queue.
//!
//! The queue is bounded. While the loop owes updates (samples per insert)
//! it does not read, the queue fills, [`Ingest::submit`] waits, the
//! transports hold their acknowledgements back, and the actors' spools
//! fill: every actor waits, and nothing grows without bound.

use std::collections::{BTreeSet, HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use cpl_common::episode::Episode;
use cpl_common::obs::ENCODING_VERSION;
use cpl_common::transport::stats::{ActorInfo, LagBucket, TransportStats};
use cpl_common::transport::{
    Arrival, Envelope, EpisodeSource, Ingest, JoinError, JoinReply, JoinRequest, PROTOCOL_VERSION, RejectReason,
    RunSpec, Shutdown, TransportKind, Verdict,
};
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::replay_log::{ReplayLog, ReplayLogError};

/// Which sequence numbers of one actor incarnation have been accepted:
/// all below `below`, and those in `extra` (arrivals past a gap).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SeenSeqs {
    pub below: u64,
    pub extra: BTreeSet<u64>,
}

impl SeenSeqs {
    pub fn contains(&self, seq: u64) -> bool {
        seq < self.below || self.extra.contains(&seq)
    }

    pub fn insert(&mut self, seq: u64) {
        if seq < self.below {
            return;
        }
        self.extra.insert(seq);
        while self.extra.remove(&self.below) {
            self.below += 1;
        }
    }
}

/// Every incarnation's accepted sequence numbers: what tells a resend
/// from a new episode, across learner restarts too (it is checkpointed).
pub type Seen = HashMap<u64, SeenSeqs>;

/// Events per second over the last [`Rate::WINDOW`].
#[derive(Debug, Default)]
struct Rate {
    events: VecDeque<(Instant, f64)>,
}

impl Rate {
    const WINDOW: Duration = Duration::from_secs(10);

    fn add(&mut self, now: Instant, amount: f64) {
        self.events.push_back((now, amount));
        self.trim(now);
    }

    fn trim(&mut self, now: Instant) {
        while self.events.front().is_some_and(|(t, _)| now.duration_since(*t) > Self::WINDOW) {
            self.events.pop_front();
        }
    }

    fn per_sec(&mut self, now: Instant, since: Instant) -> f64 {
        self.trim(now);
        let span = now.duration_since(since).min(Self::WINDOW).as_secs_f64().max(1e-3);
        self.events.iter().map(|e| e.1).sum::<f64>() / span
    }
}

struct ActorEntry {
    info: ActorInfo,
    /// The actor's secret: what its episodes carry, never published.
    incarnation: u64,
    connected: bool,
    last_seen: Instant,
    joined: Instant,
    rate: Rate,
}

#[derive(Default)]
struct Through {
    episodes: u64,
    bytes: u64,
    rate: Rate,
    byte_rate: Rate,
}

/// Lag buckets' upper bounds: 0, 1, 2, 4, ..., 2^20, then everything.
const LAG_BUCKETS: usize = 23;

fn lag_bucket(lag: u64) -> usize {
    if lag == 0 { 0 } else { (64 - (lag - 1).leading_zeros() as usize + 1).min(LAG_BUCKETS - 1) }
}

/// The ingest's part of the stats.
#[derive(Clone, Debug, Default)]
pub struct Books {
    pub transports: Vec<TransportStats>,
    pub lag: Vec<LagBucket>,
    pub rejected: Vec<(RejectReason, u64)>,
    pub actors: Vec<ActorInfo>,
}

#[derive(Default)]
struct Ledger {
    actors: HashMap<u32, ActorEntry>,
    by_incarnation: HashMap<u64, u32>,
    next_id: u32,
    through: HashMap<TransportKind, Through>,
    lag: [u64; LAG_BUCKETS],
    rejected: HashMap<RejectReason, u64>,
}

/// What must stay in order: the log, the queue behind it, and the record
/// of what was seen.
struct Writer {
    log: ReplayLog,
    queue: SyncSender<Arrival>,
    seen: Seen,
}

/// What an ingest checks episodes against.
#[derive(Clone, Debug)]
pub struct IngestRules {
    pub spec: RunSpec,
    /// Agents in a stage-2/3 episode.
    pub agents: usize,
    /// The longest episode the rules allow (the step cap plus stage 1's
    /// linger).
    pub max_len: usize,
    pub actor_timeout: Duration,
    /// Actors connected at once (`transport.max_actors`).
    pub max_actors: usize,
    /// How long a gone actor stays in the table (`transport.actor_forget_secs`).
    pub actor_forget: Duration,
}

/// What [`IngestRules::judge`] is judging.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Judging {
    /// An episode played now, by an actor of any transport or in lock-step:
    /// every check.
    Played,
    /// An episode taken back from the replay log as a run resumes: only that
    /// it is well-formed. It passed every check when it was first accepted,
    /// and it was acknowledged, which promises it is trained on. Judged
    /// again it could be refused and lost: as stale, since the resumed
    /// learner's versions have gone on past the weights it was played with,
    /// or as a misfit, since a `--branch` may change the rules it was played
    /// under (`env.vertex_rule`, `env.max_steps`).
    Logged,
}

impl IngestRules {
    /// The rules of the run `cfg` configures.
    pub fn of(cfg: &TrainConfig) -> IngestRules {
        let t = &cfg.transport;
        IngestRules {
            spec: cfg.run_spec(),
            agents: cfg.env.agents,
            max_len: (cfg.env.max_steps + cfg.curriculum.stage1_linger_steps) as usize,
            actor_timeout: Duration::from_secs_f64(t.actor_timeout_secs),
            max_actors: t.max_actors,
            actor_forget: Duration::from_secs_f64(t.actor_forget_secs),
        }
    }

    /// The one gate every episode passes before the loop takes it in: why
    /// `ep` does not belong in this run, if it does not (well-formed, for
    /// this run, played by its rules, not too old). `newest` is the newest
    /// weights version broadcast, the reference for policy lag; `lag` hears
    /// the lag of each played episode that gets that far, stale or not.
    /// Deduplication is the ingest's, by actor and sequence number, apart
    /// from this judgement of the episode itself.
    pub fn judge(&self, ep: &Episode, newest: u64, judging: Judging, lag: impl FnOnce(u64)) -> Option<Verdict> {
        if let Err(err) = ep.validate() {
            return Some(Verdict::rejected(RejectReason::Malformed, err.to_string()));
        }
        if judging == Judging::Logged {
            return None;
        }
        let r = self;
        let want = if ep.stage == 1 { 1 } else { r.agents };
        if ep.num_agents() != want {
            let detail = format!("a stage-{} episode has {} agents, this run's have {want}", ep.stage, ep.num_agents());
            return Some(Verdict::rejected(RejectReason::Mismatch, detail));
        }
        if (ep.grid.width(), ep.grid.height()) != (r.spec.size, r.spec.size) {
            let detail = format!(
                "the grid is {}x{}, this run's worlds are {}x{}",
                ep.grid.width(),
                ep.grid.height(),
                r.spec.size,
                r.spec.size
            );
            return Some(Verdict::rejected(RejectReason::Mismatch, detail));
        }
        if ep.len() > r.max_len {
            let detail = format!("{} steps, this run's episodes have at most {}", ep.len(), r.max_len);
            return Some(Verdict::rejected(RejectReason::Mismatch, detail));
        }
        // The rewards (and positions, and outcome) are the rules', not the
        // actor's word: replayed once the episode is known to fit the run.
        if let Err(err) = ep.check_rules(r.spec.vertex_rule) {
            return Some(Verdict::rejected(RejectReason::Malformed, err.to_string()));
        }
        // A version above the newest is no fault: a learner resumed from
        // its last checkpoint counts again from there, while its actors
        // still hold weights it broadcast after that checkpoint. Such an
        // episode is as fresh as any.
        let behind = newest.saturating_sub(ep.weights_version);
        lag(behind);
        if behind > r.spec.max_policy_lag {
            let detail = format!("played with weights {behind} versions old (max_policy_lag {})", r.spec.max_policy_lag);
            return Some(Verdict::rejected(RejectReason::Stale, detail));
        }
        None
    }
}

/// The learner's [`Ingest`].
pub struct LearnerIngest {
    rules: IngestRules,
    log_dir: std::path::PathBuf,
    version: AtomicU64,
    /// Episodes acknowledged, this session and the ones before.
    acknowledged: AtomicU64,
    writer: Mutex<Writer>,
    books: Mutex<Ledger>,
    started: Instant,
    shutdown: Shutdown,
    /// Set by [`LearnerIngest::close`]: episodes are refused for a retry.
    closed: std::sync::atomic::AtomicBool,
}

/// The training loop's end of the queue.
pub struct IngestQueue {
    rx: Receiver<Arrival>,
}

impl EpisodeSource for IngestQueue {
    fn recv(&mut self, timeout: Duration) -> Option<Arrival> {
        // A timeout and a closed channel alike: nothing arrived.
        self.rx.recv_timeout(timeout).ok()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl LearnerIngest {
    /// An ingest appending to a new segment of the log in `log_dir`, holding at most `queue` episodes for
    /// the loop, knowing `seen` as already accepted and `acknowledged` episodes as acknowledged before.
    pub fn new(
        rules: IngestRules,
        log_dir: &std::path::Path,
        queue: usize,
        seen: Seen,
        acknowledged: u64,
        shutdown: Shutdown,
    ) -> Result<(Arc<LearnerIngest>, IngestQueue), ReplayLogError> {
        let log = ReplayLog::open(log_dir)?;
        let (tx, rx) = sync_channel(queue);
        let ingest = LearnerIngest {
            rules,
            log_dir: log_dir.to_path_buf(),
            version: AtomicU64::new(0),
            acknowledged: AtomicU64::new(acknowledged),
            writer: Mutex::new(Writer { log, queue: tx, seen }),
            books: Mutex::new(Ledger { next_id: 1, ..Ledger::default() }),
            started: Instant::now(),
            shutdown,
            closed: Default::default(),
        };
        Ok((Arc::new(ingest), IngestQueue { rx }))
    }

    /// Stops taking episodes (the loop is stopping): each is answered
    /// `Retry`, so its actor keeps it for the next learner.
    pub fn close(&self) {
        self.closed.store(true, Ordering::SeqCst);
    }

    /// The newest weights version broadcast: the reference for policy lag.
    pub fn set_version(&self, version: u64) {
        self.version.store(version, Ordering::SeqCst);
    }

    /// Episodes acknowledged over the run: the count it started from plus
    /// every `Accepted` verdict since.
    pub fn acknowledged(&self) -> u64 {
        self.acknowledged.load(Ordering::SeqCst)
    }

    /// Deletes log segments the checkpoint at `mark` made redundant. Never
    /// waits for the writer, which may itself be waiting for the loop.
    pub fn retire_log_before(&self, mark: cpl_common::transport::LogMark) -> Result<(), ReplayLogError> {
        crate::replay_log::retire_before(&self.log_dir, mark)
    }

    /// Why `e` does not belong in this run, if it does not: the gate, with
    /// the lag of each episode counted for the stats.
    fn judge(&self, e: &Envelope) -> Option<Verdict> {
        let newest = self.version.load(Ordering::SeqCst);
        self.rules.judge(&e.episode, newest, Judging::Played, |lag| lock(&self.books).lag[lag_bucket(lag)] += 1)
    }

    fn count_rejection(&self, reason: RejectReason) {
        *lock(&self.books).rejected.entry(reason).or_default() += 1;
    }

    /// Stats rows: per transport, the policy-lag histogram, rejections and
    /// the actors.
    pub fn books(&self) -> Books {
        let now = Instant::now();
        let mut b = lock(&self.books);
        let started = self.started;
        let mut transports: Vec<_> = b
            .through
            .iter_mut()
            .map(|(k, t)| TransportStats {
                kind: Some(*k),
                episodes: t.episodes,
                bytes: t.bytes,
                episodes_per_sec: t.rate.per_sec(now, started),
                mb_per_sec: t.byte_rate.per_sec(now, started) / 1e6,
            })
            .collect();
        transports.sort_by_key(|t| t.kind);
        let mut lag = Vec::new();
        for (i, &count) in b.lag.iter().enumerate() {
            let max_lag = if i + 1 == LAG_BUCKETS {
                u64::MAX
            } else if i == 0 {
                0
            } else {
                1u64 << (i - 1)
            };
            lag.push(LagBucket { max_lag, count });
        }
        while lag.len() > 1 && lag.last().is_some_and(|l| l.count == 0) {
            lag.pop();
        }
        let rejected = RejectReason::ALL.iter().map(|r| (*r, b.rejected.get(r).copied().unwrap_or(0))).collect();
        let timeout = self.rules.actor_timeout;
        let mut actors: Vec<_> = b
            .actors
            .values_mut()
            .map(|a| {
                let mut info = a.info.clone();
                let quiet = now.duration_since(a.last_seen);
                info.last_seen_secs_ago = quiet.as_secs_f64();
                // A thread in this process is alive while it is attached;
                // a process elsewhere must keep saying so.
                info.alive = a.connected && (info.transport == Some(TransportKind::InProcess) || quiet <= timeout);
                info.episodes_per_sec = a.rate.per_sec(now, a.joined);
                info
            })
            .collect();
        actors.sort_by_key(|a| a.id);
        Books { transports, lag, rejected, actors }
    }
}

impl Ingest for LearnerIngest {
    fn join(&self, request: &JoinRequest, via: TransportKind) -> Result<JoinReply, JoinError> {
        if self.shutdown.is_triggered() {
            return Err(JoinError::ShuttingDown);
        }
        if request.protocol != PROTOCOL_VERSION {
            return Err(JoinError::Protocol { actor: request.protocol, learner: PROTOCOL_VERSION });
        }
        if request.obs_encoding != ENCODING_VERSION {
            return Err(JoinError::ObsEncoding { actor: request.obs_encoding, learner: ENCODING_VERSION });
        }
        cpl_common::transport::check_actor_name(&request.name)?;
        let now = Instant::now();
        let mut b = lock(&self.books);
        // The table keeps actors gone for up to actor_forget, no longer.
        let forget = self.rules.actor_forget;
        let forgotten: Vec<(u32, u64)> = b
            .actors
            .iter()
            .filter(|(_, a)| now.duration_since(a.last_seen) > forget)
            .map(|(&id, a)| (id, a.incarnation))
            .collect();
        for (id, incarnation) in forgotten {
            b.actors.remove(&id);
            b.by_incarnation.remove(&incarnation);
        }
        let timeout = self.rules.actor_timeout;
        let live = b
            .actors
            .values()
            .filter(|a| a.incarnation != request.incarnation)
            .filter(|a| a.connected && now.duration_since(a.last_seen) <= timeout)
            .count();
        if live >= self.rules.max_actors {
            return Err(JoinError::Full { max: self.rules.max_actors });
        }
        let id = match b.by_incarnation.get(&request.incarnation) {
            Some(&id) => id,
            None => {
                let id = b.next_id;
                b.next_id += 1;
                b.by_incarnation.insert(request.incarnation, id);
                id
            }
        };
        let entry = b.actors.entry(id).or_insert_with(|| ActorEntry {
            info: ActorInfo { id, ..ActorInfo::default() },
            incarnation: request.incarnation,
            connected: true,
            last_seen: now,
            joined: now,
            rate: Rate::default(),
        });
        entry.info.name = request.name.clone();
        entry.info.transport = Some(via);
        entry.connected = true;
        entry.last_seen = now;
        tracing::info!(actor = id, name = %request.name, transport = %via, "actor joined");
        Ok(JoinReply { actor: id, spec: self.rules.spec.clone() })
    }

    fn submit(&self, via: TransportKind, batch: Vec<Envelope>) -> Vec<Verdict> {
        if self.closed.load(Ordering::SeqCst) || self.shutdown.is_triggered() {
            // The loop takes nothing in any more: what is acknowledged now
            // waits in the log for a resume. Not acknowledging keeps it with
            // the actor, which sends it again to the next learner.
            return batch.iter().map(|_| Verdict::Retry("the learner is stopping".into())).collect();
        }
        let mut verdicts: Vec<Option<Verdict>> = Vec::with_capacity(batch.len());
        {
            let b = lock(&self.books);
            for e in &batch {
                let known = b.actors.get(&e.origin.actor).is_some_and(|a| a.incarnation == e.origin.incarnation);
                verdicts.push((!known).then(|| {
                    let detail =
                        format!("actor {} (incarnation {}) never joined", e.origin.actor, e.origin.incarnation);
                    Verdict::rejected(RejectReason::UnknownActor, detail)
                }));
            }
        }
        for (v, e) in verdicts.iter_mut().zip(&batch) {
            if v.is_none() {
                *v = self.judge(e);
            }
        }
        let mut accepted = Vec::new();
        {
            let mut w = lock(&self.writer);
            // A batch may carry the same episode twice (a resend racing
            // its original): the first one counts.
            let mut fresh = std::collections::HashSet::new();
            for (v, e) in verdicts.iter_mut().zip(&batch) {
                if v.is_none() {
                    let key = (e.origin.incarnation, e.origin.seq);
                    let seen = w.seen.get(&key.0).is_some_and(|s| s.contains(key.1));
                    if seen || !fresh.insert(key) {
                        *v = Some(Verdict::rejected(RejectReason::Duplicate, format!("seq {} seen before", key.1)));
                    } else {
                        accepted.push(e);
                    }
                }
            }
            if !accepted.is_empty() {
                let marks = match w.log.append(&accepted) {
                    Ok(m) => m,
                    Err(err) => {
                        // Nothing unlogged may be acknowledged: refuse the
                        // lot, and stop, since the run cannot keep its
                        // promise any more.
                        tracing::error!(error = %err, "cannot write the replay log; stopping");
                        self.shutdown.trigger();
                        return batch.iter().map(|_| Verdict::Retry(err.to_string())).collect();
                    }
                };
                for (e, mark) in accepted.iter().zip(marks) {
                    w.seen.entry(e.origin.incarnation).or_default().insert(e.origin.seq);
                    let arrival = Arrival { envelope: (*e).clone(), via, logged: Some(mark) };
                    // Waits while the loop is behind; an error means the
                    // loop has ended, and the episode is in the log for
                    // the next session.
                    let _ = w.queue.send(arrival);
                }
            }
        }
        let now = Instant::now();
        let mut b = lock(&self.books);
        let verdicts: Vec<Verdict> = verdicts.into_iter().map(|v| v.unwrap_or(Verdict::Accepted)).collect();
        for (v, e) in verdicts.iter().zip(&batch) {
            match v {
                Verdict::Accepted => {
                    self.acknowledged.fetch_add(1, Ordering::SeqCst);
                    let bytes = e.encoded_len() as f64;
                    let t = b.through.entry(via).or_default();
                    t.episodes += 1;
                    t.bytes += bytes as u64;
                    t.rate.add(now, 1.0);
                    t.byte_rate.add(now, bytes);
                    if let Some(a) = b.actors.get_mut(&e.origin.actor) {
                        a.info.episodes += 1;
                        a.info.playing_version = e.episode.weights_version;
                        a.last_seen = now;
                        a.rate.add(now, 1.0);
                    }
                }
                Verdict::Rejected { reason, detail } => {
                    *b.rejected.entry(*reason).or_default() += 1;
                    if reason.is_fault() {
                        tracing::warn!(actor = e.origin.actor, seq = e.origin.seq, reason = reason.name(), %detail, "episode refused");
                    }
                }
                Verdict::Retry(_) => {}
            }
        }
        verdicts
    }

    fn refuse(&self, via: TransportKind, actor: Option<u32>, reason: RejectReason, detail: &str) {
        self.count_rejection(reason);
        tracing::warn!(transport = %via, actor, reason = reason.name(), detail, "message refused");
    }

    fn heartbeat(&self, actor: u32, version: u64) {
        if let Some(a) = lock(&self.books).actors.get_mut(&actor) {
            a.last_seen = Instant::now();
            a.connected = true;
            if version > 0 {
                a.info.playing_version = version;
            }
        }
    }

    fn left(&self, actor: u32) {
        if let Some(a) = lock(&self.books).actors.get_mut(&actor) {
            a.connected = false;
            tracing::info!(actor, name = %a.info.name, "actor left");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::episode::{Episode, EpisodeRecorder};
    use cpl_common::nets::AgentNetConfig;
    use cpl_common::transport::Origin;
    use cpl_common::{Action, Env, ObsLayout, Rng, WorldSpec};

    fn rules() -> IngestRules {
        let spec = RunSpec {
            size: 6,
            density_max: 0.1,
            max_steps: 5,
            layout: ObsLayout::new(5, 2),
            model: AgentNetConfig::default(),
            stage1_density_max: 0.1,
            ..RunSpec::example("ingest-test")
        };
        IngestRules {
            spec,
            agents: 2,
            max_len: 5,
            actor_timeout: Duration::from_secs(3),
            max_actors: 64,
            actor_forget: Duration::from_secs(600),
        }
    }

    fn episode(agents: usize, size: u32, version: u64, seed: u64) -> Episode {
        let inst = WorldSpec { width: size, height: size, density: 0.0, agents }.generate(&mut Rng::new(seed)).unwrap();
        let mut env = Env::new(&inst, 5);
        let mut rec = EpisodeRecorder::new(&env, version, if agents == 1 { 1 } else { 2 });
        let stay = vec![Action::Stay; agents];
        while !env.is_done() {
            let step = env.step(&stay);
            rec.record(&stay, &env, step.team_reward);
        }
        rec.finish(&env)
    }

    fn ingest(name: &str, queue: usize) -> (Arc<LearnerIngest>, IngestQueue, u32) {
        let dir = std::env::temp_dir().join(format!("cpl-ingest-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (ingest, q) = LearnerIngest::new(rules(), &dir, queue, Seen::default(), 0, Shutdown::new()).unwrap();
        let request = JoinRequest::new("a", 9);
        let id = ingest.join(&request, TransportKind::Grpc).unwrap().actor;
        (ingest, q, id)
    }

    fn envelope(actor: u32, seq: u64, episode: Episode) -> Envelope {
        Envelope { origin: Origin { actor, incarnation: 9, seq }, episode }
    }

    fn reason(v: &Verdict) -> Option<RejectReason> {
        match v {
            Verdict::Rejected { reason, .. } => Some(*reason),
            _ => None,
        }
    }

    #[test]
    fn each_kind_of_bad_episode_gets_its_reason_and_is_counted() {
        let (ingest, mut q, id) = ingest("reasons", 16);
        ingest.set_version(20);
        let verdicts = ingest.submit(
            TransportKind::Grpc,
            vec![
                envelope(id, 0, episode(2, 6, 15, 1)),
                envelope(id, 0, episode(2, 6, 15, 1)),
                envelope(id, 1, episode(3, 6, 15, 2)),
                envelope(id, 2, episode(2, 5, 15, 3)),
                envelope(id, 3, episode(2, 6, 5, 4)),
                envelope(id + 1, 4, episode(2, 6, 15, 5)),
                envelope(id, 5, episode(2, 6, 25, 6)),
            ],
        );
        let got: Vec<_> = verdicts.iter().map(reason).collect();
        use RejectReason::*;
        assert_eq!(
            got,
            vec![None, Some(Duplicate), Some(Mismatch), Some(Mismatch), Some(Stale), Some(UnknownActor), None]
        );
        // A version above the learner's is a resumed learner's actor: fresh.
        assert!(q.recv(Duration::ZERO).is_some() && q.recv(Duration::ZERO).is_some());
        let crate::ingest::Books { lag, rejected, actors, .. } = ingest.books();
        let count = |r| rejected.iter().find(|x| x.0 == r).unwrap().1;
        assert_eq!((count(Duplicate), count(Mismatch), count(Stale), count(UnknownActor)), (1, 2, 1, 1));
        assert_eq!(lag.iter().map(|b| b.count).sum::<u64>(), 4, "every judged arrival is in the histogram: {lag:?}");
        assert_eq!(actors[0].episodes, 2);
        // The same seq later, as after a reconnect: a duplicate.
        let again = ingest.submit(TransportKind::Shm, vec![envelope(id, 5, episode(2, 6, 20, 6))]);
        assert_eq!(reason(&again[0]), Some(Duplicate));
    }

    #[test]
    fn a_full_queue_holds_the_acknowledgement_back_until_the_loop_reads() {
        let (ingest, mut q, id) = ingest("backpressure", 1);
        assert_eq!(
            ingest.submit(TransportKind::Grpc, vec![envelope(id, 0, episode(2, 6, 0, 1))]),
            vec![Verdict::Accepted]
        );
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let blocked = {
            let ingest = ingest.clone();
            std::thread::spawn(move || {
                let v = ingest.submit(TransportKind::Grpc, vec![envelope(id, 1, episode(2, 6, 0, 2))]);
                done_tx.send(v).unwrap();
            })
        };
        // The loop is behind: the second submit waits (and its actor with it).
        assert!(done_rx.recv_timeout(Duration::from_millis(300)).is_err(), "the ingest must wait for the loop");
        assert!(q.recv(Duration::from_secs(5)).is_some());
        assert_eq!(done_rx.recv_timeout(Duration::from_secs(30)).unwrap(), vec![Verdict::Accepted]);
        blocked.join().unwrap();
        assert_eq!(q.recv(Duration::from_secs(5)).unwrap().envelope.origin.seq, 1);
    }

    #[test]
    fn a_join_from_another_protocol_or_encoding_is_refused() {
        let (ingest, _q, _) = ingest("join", 1);
        let mut r = JoinRequest { name: "b".into(), incarnation: 1, protocol: 99, obs_encoding: ENCODING_VERSION };
        assert!(matches!(ingest.join(&r, TransportKind::Shm), Err(JoinError::Protocol { actor: 99, .. })));
        r.protocol = PROTOCOL_VERSION;
        r.obs_encoding = 0;
        assert!(matches!(ingest.join(&r, TransportKind::Shm), Err(JoinError::ObsEncoding { actor: 0, .. })));
        // The same incarnation rejoining keeps its id.
        r.obs_encoding = ENCODING_VERSION;
        let a = ingest.join(&r, TransportKind::Shm).unwrap().actor;
        assert_eq!(ingest.join(&r, TransportKind::Grpc).unwrap().actor, a);
    }

    #[test]
    fn seen_seqs_tell_resends_from_new_episodes_across_gaps() {
        let mut s = SeenSeqs::default();
        for seq in [0, 1, 3] {
            s.insert(seq);
        }
        assert!(s.contains(0) && s.contains(1) && s.contains(3));
        assert!(!s.contains(2) && !s.contains(4));
        s.insert(2);
        assert_eq!((s.below, s.extra.len()), (4, 0));
    }

    #[test]
    fn lag_buckets_double() {
        let got: Vec<_> = [0, 1, 2, 3, 4, 5, 8, 9, u64::MAX].iter().map(|&l| lag_bucket(l)).collect();
        assert_eq!(got, vec![0, 1, 2, 3, 3, 4, 4, 5, LAG_BUCKETS - 1]);
    }
}
