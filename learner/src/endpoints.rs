//! The learner's listening ends: the gRPC server (the `Learner` and
//! `Stats` services, health, reflection) and the iceoryx2 server, wired to
//! one ingest and one stats source.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use cpl_common::transport::grpc::{GrpcError, GrpcServer, GrpcServerConfig, TlsFiles, serve};
use cpl_common::transport::shm::{ShmConfig, ShmServer};
use cpl_common::transport::stats::StatsSource;
use cpl_common::transport::{Ingest, Shutdown, WeightsPublisher};

use crate::config::TrainConfig;
use crate::run_dir::RunDir;

/// Who may act for the run, and how the gRPC server proves who it is.
#[derive(Clone, Debug, Default)]
pub struct Access {
    /// When set, `Join`, `PushEpisodes` and `SubscribeWeights` need
    /// `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// PEM certificate and key: serve gRPC over TLS.
    pub tls: Option<(PathBuf, PathBuf)>,
}

/// Where to listen for gRPC, and what to do when the port is taken.
#[derive(Clone, Debug)]
pub struct GrpcListen {
    pub addr: String,
    /// Fall back to a free port (the embedded default, whose gRPC port
    /// serves only stats: a second run on the host must still start).
    pub any_port_if_taken: bool,
}

pub struct Endpoints {
    grpc: Option<GrpcServer>,
    shm: Option<ShmServer>,
}

fn resolve(addr: &str) -> Result<SocketAddr> {
    addr.to_socket_addrs()
        .with_context(|| format!("gRPC address {addr:?}: expected host:port"))?
        .next()
        .with_context(|| format!("gRPC address {addr:?} resolves to nothing"))
}

impl Endpoints {
    pub fn start(
        cfg: &TrainConfig,
        grpc: Option<GrpcListen>,
        shm: Option<String>,
        access: &Access,
        ingest: Arc<dyn Ingest>,
        stats: Arc<dyn StatsSource>,
        shutdown: &Shutdown,
    ) -> Result<Endpoints> {
        let mut endpoints = Endpoints { grpc: None, shm: None };
        if let Some(listen) = grpc {
            let mut c = GrpcServerConfig::new(resolve(&listen.addr)?);
            c.token = access.token.clone();
            c.tls = access.tls.clone().map(|(cert_pem, key_pem)| TlsFiles { cert_pem, key_pem });
            c.max_episode_bytes = cfg.transport.max_episode_bytes;
            let server = match serve(c.clone(), ingest.clone(), stats.clone(), shutdown.clone()) {
                Err(GrpcError::Bind { source, .. })
                    if listen.any_port_if_taken && source.kind() == std::io::ErrorKind::AddrInUse =>
                {
                    tracing::warn!(addr = %c.addr, "the gRPC port is taken; listening on a free one instead");
                    c.addr.set_port(0);
                    serve(c, ingest.clone(), stats.clone(), shutdown.clone())?
                }
                other => other?,
            };
            let scheme = if access.tls.is_some() { "https" } else { "http" };
            let url = format!("{scheme}://{}", server.local_addr());
            // Tests, scripts and `cpl-learner stats` find the port here.
            let file = RunDir::new(&cfg.run.out_dir).root.join("learner.url");
            cpl_common::checkpoint::write_atomic(&file, format!("{url}\n").as_bytes())?;
            tracing::info!(%url, "gRPC: Learner, Stats, health and reflection");
            endpoints.grpc = Some(server);
        }
        if let Some(run) = shm {
            let mut c = ShmConfig::new(run.clone());
            c.max_episode_bytes = cfg.transport.max_episode_bytes;
            c.max_actors = cfg.transport.max_actors;
            c.max_in_flight = c.max_in_flight.max(cfg.transport.spool);
            c.probe = cpl_common::transport::shm::own_probe();
            let server = ShmServer::start(c, ingest.clone(), shutdown.clone())
                .with_context(|| format!("serving iceoryx2 actors of run {run:?}"))?;
            tracing::info!(%run, "iceoryx2: actors on this host join with `cpl-actor run --shm {run}`");
            endpoints.shm = Some(server);
        }
        Ok(endpoints)
    }

    pub fn grpc_addr(&self) -> Option<SocketAddr> {
        self.grpc.as_ref().map(|g| g.local_addr())
    }

    pub fn publishers(&self) -> Vec<Box<dyn WeightsPublisher>> {
        let mut out: Vec<Box<dyn WeightsPublisher>> = Vec::new();
        if let Some(g) = &self.grpc {
            out.push(Box::new(g.publisher()));
        }
        if let Some(s) = &self.shm {
            out.push(Box::new(s.publisher()));
        }
        out
    }

    pub fn stop(&mut self) {
        drop(self.shm.take());
        if let Some(g) = self.grpc.take()
            && let Err(e) = g.stop()
        {
            tracing::warn!(error = %e, "stopping the gRPC server");
        }
    }
}
