//! The `cpl.v1.Stats` service: the learner's [`StatsSource`] for anyone
//! who asks (a dashboard, `grpcurl`, the `stats` subcommand). Readable
//! without the token: it carries no training data.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use super::learner_service::blocking;
use super::proto as pb;
use crate::transport::Shutdown;
use crate::transport::stats::StatsSource;

/// Bounds of a watch's interval: fast enough for a live view, slow enough
/// that a careless client cannot make the learner spin.
const MIN_INTERVAL: Duration = Duration::from_millis(100);
const MAX_INTERVAL: Duration = Duration::from_secs(60);
const DEFAULT_INTERVAL: Duration = Duration::from_secs(1);

pub(super) struct StatsService {
    pub stats: Arc<dyn StatsSource>,
    pub stop: Shutdown,
}

/// A watch's interval from the request's milliseconds (0: the default).
pub fn watch_interval(ms: u32) -> Duration {
    if ms == 0 { DEFAULT_INTERVAL } else { Duration::from_millis(ms.into()).clamp(MIN_INTERVAL, MAX_INTERVAL) }
}

async fn snapshot(stats: &Arc<dyn StatsSource>) -> Result<pb::StatsReply, Status> {
    let stats = stats.clone();
    // The learner takes its locks to build a snapshot.
    blocking("stats snapshot", move || pb::StatsReply::from(&stats.snapshot())).await
}

#[tonic::async_trait]
impl pb::stats_server::Stats for StatsService {
    async fn get_stats(&self, _request: Request<pb::GetStatsRequest>) -> Result<Response<pb::StatsReply>, Status> {
        Ok(Response::new(snapshot(&self.stats).await?))
    }

    type WatchStatsStream = ReceiverStream<Result<pb::StatsReply, Status>>;

    async fn watch_stats(
        &self,
        request: Request<pb::WatchStatsRequest>,
    ) -> Result<Response<Self::WatchStatsStream>, Status> {
        let interval = watch_interval(request.into_inner().interval_ms);
        let (tx, out) = mpsc::channel(1);
        let (stats, stop) = (self.stats.clone(), self.stop.clone());
        tokio::spawn(async move {
            let mut ticks = tokio::time::interval(interval);
            ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = stop.triggered() => return,
                    _ = tx.closed() => return,
                    _ = ticks.tick() => {}
                }
                let reply = snapshot(&stats).await;
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    return;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(out)))
    }
}
