//! The learner's listening ends: the gRPC server (the `Learner` and
//! `Stats` services, health, reflection) and the iceoryx2 server, wired to
//! one ingest and one stats source.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use cpl_common::transport::stats::StatsSource;
use cpl_common::transport::{Ingest, Shutdown, WeightsPublisher};

use crate::config::TrainConfig;

/// Who may act for the run, and how the gRPC server proves who it is.
#[derive(Clone, Debug, Default)]
pub struct Access {
    /// When set, `Join`, `PushEpisodes` and `SubscribeWeights` need
    /// `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// PEM certificate and key: serve gRPC over TLS.
    pub tls: Option<(PathBuf, PathBuf)>,
}

pub struct Endpoints {
    grpc_addr: Option<SocketAddr>,
}

impl Endpoints {
    pub fn start(
        _cfg: &TrainConfig,
        grpc: Option<String>,
        shm: Option<String>,
        _access: &Access,
        _ingest: Arc<dyn Ingest>,
        _stats: Arc<dyn StatsSource>,
        _shutdown: &Shutdown,
    ) -> Result<Endpoints> {
        if grpc.is_some() || shm.is_some() {
            tracing::warn!("the gRPC and shm endpoints are not wired yet");
        }
        Ok(Endpoints { grpc_addr: None })
    }

    pub fn grpc_addr(&self) -> Option<SocketAddr> {
        self.grpc_addr
    }

    pub fn publishers(&self) -> Vec<Box<dyn WeightsPublisher>> {
        Vec::new()
    }

    pub fn stop(&mut self) {}
}
