//! The `cpl.v1.Learner` service: joins, the episode stream and the weights
//! stream, in front of the learner's [`Ingest`].
//!
//! [`Ingest`] blocks (it fsyncs the replay log and holds actors back while
//! training is behind), so every call goes through `spawn_blocking`; the
//! episodes already waiting on a stream go to it as one batch, so one
//! fsync covers them all (group commit). Acks go back in arrival order.

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::{MetadataMap, MetadataValue};
use tonic::{Code, Request, Response, Status, Streaming};

use super::convert::{WEIGHTS_CHUNK, ack, envelope_from_pb, weights_chunks};
use super::proto as pb;
use super::proto::push_request::Kind;
use crate::transport::{Ingest, JoinError, JoinRequest, RejectReason, Shutdown, TransportKind, Verdict, Weights};

/// Metadata key of a rejected episode's seq in a push stream's final status.
pub const REJECTED_SEQ: &str = "cpl-rejected-seq";
/// Metadata key of the rejection reason's name, next to [`REJECTED_SEQ`].
pub const REJECT_REASON: &str = "cpl-reject-reason";

/// Episodes at most per `submit` (the rest wait for the next batch).
const BATCH_MAX: usize = 64;
/// Episodes decoded off the wire and waiting for `submit`; beyond that the
/// stream stops being read, and HTTP/2 flow control holds the actor back.
const QUEUE: usize = 64;
/// Acks waiting to be written to a slow peer.
const OUT_QUEUE: usize = 64;
/// Weights chunks (1 MiB copies each) made ahead of a subscriber: few, so
/// a hundred slow actors do not hold a hundred copies of the network.
const WEIGHTS_QUEUE: usize = 2;

/// What the service needs to know of the server's configuration.
#[derive(Clone, Debug)]
pub(super) struct Limits {
    pub max_episode_bytes: usize,
    /// A push stream silent (no episode, no heartbeat) this long is ended.
    pub idle_timeout: Duration,
}

pub(super) struct LearnerService {
    pub ingest: Arc<dyn Ingest>,
    pub weights: watch::Receiver<Option<Arc<Weights>>>,
    pub limits: Limits,
    /// The server's stop: open streams end when it triggers, so a graceful
    /// shutdown does not wait for actors to hang up.
    pub stop: Shutdown,
}

/// Runs a blocking [`Ingest`] call off the async workers.
pub(super) async fn blocking<T: Send + 'static>(
    what: &'static str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f).await.map_err(|e| Status::internal(format!("the learner's {what} failed: {e}")))
}

/// A push stream's final status for the episode `seq`, with the seq and the
/// reason also in the metadata so the actor can drop that episode.
pub fn rejection(code: Code, seq: u64, reason: RejectReason, detail: &str) -> Status {
    let mut md = MetadataMap::new();
    md.insert(REJECTED_SEQ, MetadataValue::from(seq));
    md.insert(REJECT_REASON, MetadataValue::from_static(reason.name()));
    Status::with_metadata(code, format!("episode seq {seq} rejected ({}): {detail}", reason.name()), md)
}

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerService {
    async fn join(&self, request: Request<pb::JoinRequest>) -> Result<Response<pb::JoinReply>, Status> {
        let join: JoinRequest = request.into_inner().into();
        let ingest = self.ingest.clone();
        match blocking("join", move || ingest.join(&join, TransportKind::Grpc)).await? {
            Ok(reply) => {
                let mut reply = pb::JoinReply::from(&reply);
                reply.max_episode_bytes = self.limits.max_episode_bytes as u64;
                Ok(Response::new(reply))
            }
            Err(e @ JoinError::ShuttingDown) => Err(Status::unavailable(e.to_string())),
            Err(e @ JoinError::Full { .. }) => Err(Status::resource_exhausted(e.to_string())),
            Err(e @ JoinError::Name { .. }) => Err(Status::invalid_argument(e.to_string())),
            Err(e) => Err(Status::failed_precondition(e.to_string())),
        }
    }

    type PushEpisodesStream = ReceiverStream<Result<pb::Ack, Status>>;

    async fn push_episodes(
        &self,
        request: Request<Streaming<pb::PushRequest>>,
    ) -> Result<Response<Self::PushEpisodesStream>, Status> {
        let (acks, out) = mpsc::channel(OUT_QUEUE);
        let push = Push {
            ingest: self.ingest.clone(),
            limits: self.limits.clone(),
            stop: self.stop.clone(),
            actor: Arc::new(OnceLock::new()),
        };
        tokio::spawn(push.run(request.into_inner(), acks));
        Ok(Response::new(ReceiverStream::new(out)))
    }

    type SubscribeWeightsStream = ReceiverStream<Result<pb::WeightsChunk, Status>>;

    async fn subscribe_weights(
        &self,
        request: Request<pb::SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let (tx, out) = mpsc::channel(WEIGHTS_QUEUE);
        tokio::spawn(send_weights(self.weights.clone(), request.into_inner().have_version, tx, self.stop.clone()));
        Ok(Response::new(ReceiverStream::new(out)))
    }
}

/// What the stream reader hands the batcher.
enum Incoming {
    Episode(pb::Episode),
    /// The stream must end with this status once what came before it is
    /// answered.
    Fault(Status),
}

/// One push stream.
struct Push {
    ingest: Arc<dyn Ingest>,
    limits: Limits,
    stop: Shutdown,
    /// The actor the stream speaks for (the first id it named), told
    /// [`Ingest::left`] when the stream ends.
    actor: Arc<OnceLock<u32>>,
}

impl Push {
    async fn run(self, inbound: Streaming<pb::PushRequest>, acks: mpsc::Sender<Result<pb::Ack, Status>>) {
        let (tx, rx) = mpsc::channel(QUEUE);
        let reader = tokio::spawn(read(inbound, tx, self.ingest.clone(), self.limits.clone(), self.actor.clone()));
        self.answer(rx, &acks).await;
        reader.abort();
        let _ = reader.await;
        if let Some(&actor) = self.actor.get() {
            let ingest = self.ingest.clone();
            let _ = blocking("left", move || ingest.left(actor)).await;
        }
    }

    /// Submits what arrives in batches and acks it, until the stream ends,
    /// a fault ends it, or the server stops.
    async fn answer(&self, mut rx: mpsc::Receiver<Incoming>, acks: &mpsc::Sender<Result<pb::Ack, Status>>) {
        loop {
            let first = tokio::select! {
                biased;
                _ = self.stop.triggered() => {
                    let _ = acks.send(Err(Status::unavailable("the learner is shutting down"))).await;
                    return;
                }
                first = rx.recv() => first,
            };
            let mut batch = Vec::new();
            let mut fault = None;
            let mut next = first;
            while let Some(incoming) = next {
                match incoming {
                    Incoming::Episode(e) => batch.push(e),
                    Incoming::Fault(status) => {
                        fault = Some(status);
                        break;
                    }
                }
                if batch.len() >= BATCH_MAX {
                    break;
                }
                next = rx.try_recv().ok();
            }
            if batch.is_empty() && fault.is_none() {
                return; // the actor closed its side and everything is answered
            }
            let ingest = self.ingest.clone();
            let judged = tokio::select! {
                // A submit held back by training must not hold up a stop;
                // what it takes in unanswered comes again as duplicates.
                _ = self.stop.triggered() => Err(Status::unavailable("the learner is shutting down")),
                judged = blocking("submit", move || judge(ingest.as_ref(), batch)) => judged,
            };
            let (answers, judged_fault) = match judged {
                Ok(judged) => judged,
                Err(status) => (Vec::new(), Some(status)),
            };
            for a in answers {
                if acks.send(Ok(a)).await.is_err() {
                    return; // the actor hung up; its resends will be deduplicated
                }
            }
            if let Some(status) = judged_fault.or(fault) {
                let _ = acks.send(Err(status)).await;
                return;
            }
        }
    }
}

/// Decodes and submits a batch (blocking). Returns the acks up to the first
/// faulty episode, and the status that ends the stream there if there is
/// one. Episodes after a faulty one in the same batch may have been taken
/// in; the actor resends them and they are answered as duplicates.
fn judge(ingest: &dyn Ingest, batch: Vec<pb::Episode>) -> (Vec<pb::Ack>, Option<Status>) {
    let mut envelopes = Vec::with_capacity(batch.len());
    let mut fault = None;
    for e in &batch {
        match envelope_from_pb(e) {
            Ok(envelope) => envelopes.push(envelope),
            Err(detail) => {
                ingest.refuse(TransportKind::Grpc, Some(e.actor_id), RejectReason::Malformed, &detail);
                fault = Some(rejection(Code::InvalidArgument, e.seq, RejectReason::Malformed, &detail));
                break;
            }
        }
    }
    let seqs: Vec<u64> = envelopes.iter().map(|e| e.origin.seq).collect();
    let verdicts = if envelopes.is_empty() { Vec::new() } else { ingest.submit(TransportKind::Grpc, envelopes) };
    if verdicts.len() != seqs.len() {
        let status = Status::internal(format!("the learner answered {} of {} episodes", verdicts.len(), seqs.len()));
        return (Vec::new(), Some(status));
    }
    let mut acks = Vec::with_capacity(seqs.len());
    for (seq, verdict) in seqs.into_iter().zip(&verdicts) {
        if let Verdict::Rejected { reason, detail } = verdict
            && reason.is_fault()
        {
            return (acks, Some(rejection(Code::InvalidArgument, seq, *reason, detail)));
        }
        acks.push(ack(seq, verdict));
    }
    (acks, fault)
}

/// Reads a push stream: heartbeats go straight to the ingest, episodes to
/// the batcher after the size check. Ends (dropping `tx`) when the actor
/// closes its side, the connection breaks, or on a fault.
async fn read(
    mut inbound: Streaming<pb::PushRequest>,
    tx: mpsc::Sender<Incoming>,
    ingest: Arc<dyn Ingest>,
    limits: Limits,
    actor: Arc<OnceLock<u32>>,
) {
    loop {
        let message = match tokio::time::timeout(limits.idle_timeout, inbound.message()).await {
            Ok(Ok(Some(m))) => m,
            Ok(Ok(None)) => return,
            Ok(Err(status)) if status.code() == Code::OutOfRange => {
                // tonic's own limit (set above ours): the message is too big
                // to even read its seq.
                let detail = format!("a push message over the limit of {} bytes", limits.max_episode_bytes);
                let who = actor.get().copied();
                let _ = blocking("refuse", {
                    let ingest = ingest.clone();
                    let detail = detail.clone();
                    move || ingest.refuse(TransportKind::Grpc, who, RejectReason::Oversized, &detail)
                })
                .await;
                let _ = tx.send(Incoming::Fault(Status::resource_exhausted(detail))).await;
                return;
            }
            Ok(Err(status)) if status.code() == Code::Internal && status.message().contains("decode") => {
                // Bytes that are no PushRequest: the sender's fault, counted
                // and answered as one, not a quiet end of the stream.
                let detail = format!("a push message that does not decode: {}", status.message());
                let who = actor.get().copied();
                let _ = blocking("refuse", {
                    let ingest = ingest.clone();
                    let detail = detail.clone();
                    move || ingest.refuse(TransportKind::Grpc, who, RejectReason::Malformed, &detail)
                })
                .await;
                let _ = tx.send(Incoming::Fault(Status::invalid_argument(format!("malformed: {detail}")))).await;
                return;
            }
            Ok(Err(_)) => return, // the connection broke; nobody is left to answer
            Err(_) => {
                let silent = format!("no episode nor heartbeat for {:?}", limits.idle_timeout);
                let _ = tx.send(Incoming::Fault(Status::deadline_exceeded(silent))).await;
                return;
            }
        };
        let (who, version, episode) = match message.kind {
            Some(Kind::Heartbeat(h)) => (h.actor_id, h.playing_version, None),
            Some(Kind::Episode(e)) => (e.actor_id, e.weights_version, Some(e)),
            None => {
                let status = Status::invalid_argument("a push message with neither an episode nor a heartbeat");
                let _ = tx.send(Incoming::Fault(status)).await;
                return;
            }
        };
        let _ = actor.set(who);
        let hb = ingest.clone();
        // Not awaited: a heartbeat must not hold up the episodes behind it.
        tokio::task::spawn_blocking(move || hb.heartbeat(who, version));
        let Some(episode) = episode else { continue };
        if episode.body.len() > limits.max_episode_bytes {
            let detail =
                format!("{} bytes, over the learner's limit of {}", episode.body.len(), limits.max_episode_bytes);
            let seq = episode.seq;
            let _ = blocking("refuse", {
                let ingest = ingest.clone();
                let detail = detail.clone();
                move || ingest.refuse(TransportKind::Grpc, Some(who), RejectReason::Oversized, &detail)
            })
            .await;
            let status = rejection(Code::ResourceExhausted, seq, RejectReason::Oversized, &detail);
            let _ = tx.send(Incoming::Fault(status)).await;
            return;
        }
        if tx.send(Incoming::Episode(episode)).await.is_err() {
            return; // the batcher ended the stream
        }
    }
}

/// Streams the newest weights (and each newer one) to one subscriber.
async fn send_weights(
    mut weights: watch::Receiver<Option<Arc<Weights>>>,
    mut have: Option<u64>,
    tx: mpsc::Sender<Result<pb::WeightsChunk, Status>>,
    stop: Shutdown,
) {
    loop {
        let newest = weights.borrow_and_update().clone();
        if let Some(w) = newest
            && have.is_none_or(|h| w.version > h)
        {
            for chunk in weights_chunks(&w, WEIGHTS_CHUNK) {
                tokio::select! {
                    _ = stop.triggered() => return,
                    sent = tx.send(Ok(chunk)) => if sent.is_err() { return },
                }
            }
            have = Some(w.version);
        }
        tokio::select! {
            _ = stop.triggered() => {
                let _ = tx.send(Err(Status::unavailable("the learner is shutting down"))).await;
                return;
            }
            _ = tx.closed() => return,
            changed = weights.changed() => if changed.is_err() { return },
        }
    }
}
