//! The learner's gRPC server: the `Learner` and `Stats` services, health
//! (`grpc.health.v1`), reflection (v1 and v1alpha, so `grpcurl` needs no
//! copy of the proto), the bearer token, and optional TLS.
//!
//! It runs on its own small tokio runtime on a background thread, so the
//! learner stays a plain threaded program: [`serve`] returns once the port
//! is bound and health says SERVING; the server stops gracefully when the
//! run's [`Shutdown`] triggers or its handle is dropped.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};
use tonic_health::ServingStatus;

use super::incoming::{ConnectionLimits, guarded};
use super::learner_service::{LearnerService, Limits};
use super::proto::learner_server::LearnerServer;
use super::proto::stats_server::StatsServer;
use super::proto::{self as pb};
use super::stats_service::StatsService;
use crate::transport::stats::StatsSource;
use crate::transport::{Ingest, LinkError, Shutdown, Weights, WeightsPublisher};

/// The services health reports on, besides "" (the whole server).
pub const SERVICES: [&str; 2] = [
    <LearnerServer<LearnerService> as tonic::server::NamedService>::NAME,
    <StatsServer<StatsService> as tonic::server::NamedService>::NAME,
];

/// How long a stopping server waits for open calls to finish before it
/// drops them.
const GRACE: Duration = Duration::from_secs(5);

/// A PEM certificate chain and its private key, as files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TlsFiles {
    pub cert_pem: PathBuf,
    pub key_pem: PathBuf,
}

#[derive(Clone, Debug)]
pub struct GrpcServerConfig {
    /// Where to listen; port 0 picks a free one ([`GrpcServer::local_addr`]).
    pub addr: SocketAddr,
    /// When set, `Learner` calls need `authorization: Bearer <token>`.
    pub token: Option<String>,
    pub tls: Option<TlsFiles>,
    /// The largest episode body taken; a larger one ends its stream with
    /// RESOURCE_EXHAUSTED.
    pub max_episode_bytes: usize,
    /// A push stream without any message for this long is ended (actors
    /// heartbeat every second).
    pub idle_timeout: Duration,
    /// Deadline of the unary calls (Join, GetStats) on the server's side.
    pub request_timeout: Duration,
    /// Connections open at once, and how soon a new one must speak.
    pub connections: ConnectionLimits,
}

impl GrpcServerConfig {
    pub const DEFAULT_MAX_EPISODE_BYTES: usize = 64 << 20;

    /// Plaintext, no token, the default limits.
    pub fn new(addr: SocketAddr) -> GrpcServerConfig {
        GrpcServerConfig {
            addr,
            token: None,
            tls: None,
            max_episode_bytes: Self::DEFAULT_MAX_EPISODE_BYTES,
            idle_timeout: Duration::from_secs(30),
            request_timeout: Duration::from_secs(30),
            connections: ConnectionLimits::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GrpcError {
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("gRPC server: {what}: {source}")]
    Io { what: &'static str, source: std::io::Error },
    #[error("TLS: cannot read {path}: {source}")]
    TlsFile { path: PathBuf, source: std::io::Error },
    #[error("TLS: {0}")]
    Tls(tonic::transport::Error),
    #[error("reflection service: {0}")]
    Reflection(String),
    #[error("gRPC server on {addr} failed: {source}")]
    Serve { addr: SocketAddr, source: tonic::transport::Error },
    #[error("the gRPC server thread panicked")]
    Panicked,
}

/// The running server. Dropping it stops the server (not the run).
pub struct GrpcServer {
    local_addr: SocketAddr,
    weights: Arc<watch::Sender<Option<Arc<Weights>>>>,
    stop: Shutdown,
    thread: Option<JoinHandle<Result<(), GrpcError>>>,
}

impl GrpcServer {
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The learner's way to broadcast weights to this server's actors.
    pub fn publisher(&self) -> GrpcPublisher {
        GrpcPublisher { weights: self.weights.clone() }
    }

    /// Stops the server (open streams end with UNAVAILABLE) and waits for it.
    pub fn stop(mut self) -> Result<(), GrpcError> {
        self.stop.trigger();
        self.join()
    }

    /// Waits until the server stopped (after the run's shutdown triggered).
    pub fn wait(mut self) -> Result<(), GrpcError> {
        self.join()
    }

    fn join(&mut self) -> Result<(), GrpcError> {
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| GrpcError::Panicked)?,
            None => Ok(()),
        }
    }
}

impl Drop for GrpcServer {
    fn drop(&mut self) {
        self.stop.trigger();
        if let Err(e) = self.join() {
            tracing::warn!("{e}");
        }
    }
}

/// Latest wins: the newest weights wait for late joiners, and every
/// subscriber is woken; a slow one skips versions.
#[derive(Clone)]
pub struct GrpcPublisher {
    weights: Arc<watch::Sender<Option<Arc<Weights>>>>,
}

impl WeightsPublisher for GrpcPublisher {
    fn publish(&mut self, weights: Arc<Weights>) -> Result<(), LinkError> {
        self.weights.send_replace(Some(weights));
        Ok(())
    }
}

/// Starts the server; returns once it listens and reports SERVING.
pub fn serve(
    cfg: GrpcServerConfig,
    ingest: Arc<dyn Ingest>,
    stats: Arc<dyn StatsSource>,
    shutdown: Shutdown,
) -> Result<GrpcServer, GrpcError> {
    let listener =
        std::net::TcpListener::bind(cfg.addr).map_err(|source| GrpcError::Bind { addr: cfg.addr, source })?;
    let io = |what| move |source| GrpcError::Io { what, source };
    listener.set_nonblocking(true).map_err(io("making the listener non-blocking"))?;
    let local_addr = listener.local_addr().map_err(io("reading the bound address"))?;
    let tls = cfg.tls.as_ref().map(identity).transpose()?;

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("cpl-grpc")
        .enable_all()
        .build()
        .map_err(io("starting the runtime"))?;
    let incoming = {
        let _in_runtime = runtime.enter();
        let listener = tokio::net::TcpListener::from_std(listener).map_err(io("registering the listener"))?;
        guarded(listener, cfg.connections)
    };

    let stop = Shutdown::new();
    let (weights, weights_rx) = watch::channel(None);
    let (health, health_service) = tonic_health::server::health_reporter();
    runtime.block_on(set_health(&health, ServingStatus::Serving));

    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1().map_err(|e| GrpcError::Reflection(e.to_string()))?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(|e| GrpcError::Reflection(e.to_string()))?;

    let limits = Limits { max_episode_bytes: cfg.max_episode_bytes, idle_timeout: cfg.idle_timeout };
    let learner = LearnerServer::new(LearnerService { ingest, weights: weights_rx, limits, stop: stop.clone() })
        // Above our own limit, so the service sees an oversized episode and
        // can name its seq (tonic's own refusal is OUT_OF_RANGE, nameless).
        .max_decoding_message_size(cfg.max_episode_bytes.saturating_add(64 << 10));
    let learner = InterceptedService::new(learner, Bearer::new(cfg.token.as_deref()));
    let stats = StatsServer::new(StatsService { stats, stop: stop.clone() });

    let mut builder = Server::builder()
        .timeout(cfg.request_timeout)
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        // Weights are megabytes: let the flow-control window grow to the
        // link's bandwidth-delay product instead of 64 KiB per round trip.
        .http2_adaptive_window(Some(true));
    if let Some(identity) = tls {
        builder = builder.tls_config(ServerTlsConfig::new().identity(identity)).map_err(GrpcError::Tls)?;
    }
    let router = builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(learner)
        .add_service(stats);

    let thread_stop = stop.clone();
    let thread = std::thread::Builder::new()
        .name("cpl-grpc-server".into())
        .spawn(move || {
            let result = runtime.block_on(async move {
                tokio::spawn({
                    let stop = thread_stop.clone();
                    async move {
                        shutdown.triggered().await;
                        stop.trigger();
                    }
                });
                let stopping = {
                    let stop = thread_stop.clone();
                    async move {
                        stop.triggered().await;
                        set_health(&health, ServingStatus::NotServing).await;
                    }
                };
                let served = router.serve_with_incoming_shutdown(incoming, stopping);
                tokio::select! {
                    r = served => r.map_err(|source| GrpcError::Serve { addr: local_addr, source }),
                    // Whatever has not finished after the grace is dropped.
                    _ = async { thread_stop.triggered().await; tokio::time::sleep(GRACE).await } => Ok(()),
                }
            });
            // Blocking ingest calls still running are left to finish alone.
            runtime.shutdown_timeout(Duration::from_secs(1));
            result
        })
        .map_err(io("starting the server thread"))?;

    Ok(GrpcServer { local_addr, weights: Arc::new(weights), stop, thread: Some(thread) })
}

async fn set_health(health: &tonic_health::server::HealthReporter, status: ServingStatus) {
    for service in ["", SERVICES[0], SERVICES[1]] {
        health.set_service_status(service, status).await;
    }
}

fn identity(files: &TlsFiles) -> Result<Identity, GrpcError> {
    let read = |path: &Path| std::fs::read(path).map_err(|source| GrpcError::TlsFile { path: path.to_owned(), source });
    Ok(Identity::from_pem(read(&files.cert_pem)?, read(&files.key_pem)?))
}

/// Checks `authorization: Bearer <token>` on the `Learner` calls.
#[derive(Clone)]
struct Bearer {
    /// The whole expected header value; `None`: no token needed.
    expected: Option<Arc<[u8]>>,
}

impl Bearer {
    fn new(token: Option<&str>) -> Bearer {
        Bearer { expected: token.map(|t| Arc::from(format!("Bearer {t}").into_bytes())) }
    }
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(request) };
        let given = request.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        if constant_time_eq(given, expected) {
            Ok(request)
        } else {
            Err(Status::unauthenticated("this learner needs `authorization: Bearer <token>` with its token"))
        }
    }
}

/// Equality whose time does not depend on where the inputs differ (only on
/// their lengths), so the token cannot be guessed byte by byte.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| std::hint::black_box(acc | (x ^ y)));
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_by_value_and_length() {
        assert!(constant_time_eq(b"Bearer abc", b"Bearer abc"));
        assert!(!constant_time_eq(b"Bearer abd", b"Bearer abc"));
        assert!(!constant_time_eq(b"Bearer ab", b"Bearer abc"));
        assert!(!constant_time_eq(b"", b"Bearer abc"));
    }
}
