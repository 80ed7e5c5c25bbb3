//! The network server (`recell serve`): axum routes for the `recell.v1`
//! WebSocket stream and the operational endpoints, admission (API keys,
//! Origin allow-list, session slots, measured load), and graceful shutdown. The model runs
//! on the engine's threads; this module only moves messages and enforces
//! limits, so it never blocks the async runtime.
//!
//! Routes: `/v1/stream` (WebSocket, see proto/PROTOCOL.md), `/healthz`
//! (alive), `/readyz` (serving with room for a session, else 503), `/metrics`
//! (Prometheus text), `/v1/model` (the models, their skeletons and targets), and `/` (the web/
//! folder).
//!
//! Shutdown: when the `shutdown` future of [`run`] completes the listener
//! stops accepting, every session is told `going_away` and finished like an
//! `end` (the poses of the audio received still go out); sessions still
//! running when the grace period is over get an error and are closed.

pub mod admission;
pub mod capacity;
pub mod config;
mod live;
pub mod metrics;
pub mod models;
pub mod protocol;
mod session;
pub mod targets;

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Weak};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::Router;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::{ConnectInfo, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::serve::ListenerExt;
use serde::Deserialize;
use tokio::net::TcpListener;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, watch};
use tower_http::services::ServeDir;
use tracing::{info, warn};

pub use config::{Limits, LogFormat, ServerConfig};
pub use metrics::Metrics;
pub use models::{BundleDir, NamedModel};

use crate::engine::{EngineOptions, TickObserver};
use capacity::{FullTicks, LoadMeter};
use models::Models;

/// Where the server is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Serving,
    /// Shutting down: sessions finish what they have.
    Draining,
    /// The grace period is over: sessions still open are closed.
    Closing,
}

/// What every request handler shares.
pub struct AppState {
    config: ServerConfig,
    models: Models,
    metrics: Arc<Metrics>,
    slots: Arc<Semaphore>,
    load: LoadMeter,
    phase: watch::Sender<Phase>,
    /// Distinguishes this process's session ids from another's.
    instance: String,
}

/// Serves until `shutdown` completes, then drains (see the module docs).
pub async fn run(
    config: ServerConfig,
    models: Vec<NamedModel>,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.check().map_err(anyhow::Error::msg)?;
    let metrics = Arc::new(Metrics::new());
    let fps = models.first().map_or(30.0, |named| named.model.bundle.fps);
    let full_ticks = Arc::new(FullTicks::new(config.max_batch, fps));
    let options = EngineOptions {
        threads: config.engine_threads,
        batching: config.batching(),
        observer: Arc::new(TickObservers {
            metrics: metrics.clone(),
            full_ticks: full_ticks.clone(),
        }),
    };
    let models = Models::start(models, &config, &options)?;
    let web = web_dir(config.web.as_deref());
    let session_seconds = session_seconds(&models, config.max_batch).await?;
    info!(
        cpu_seconds = format!("{session_seconds:.4}"),
        "CPU seconds per second one more session adds in a full tick"
    );
    let state = Arc::new(AppState {
        slots: Arc::new(Semaphore::new(config.limits.max_sessions)),
        load: LoadMeter::new(config.limits.max_cpu_load, session_seconds, full_ticks),
        phase: watch::Sender::new(Phase::Serving),
        models,
        instance: instance_id(),
        metrics,
        config,
    });
    tokio::spawn(measure_load(Arc::downgrade(&state)));
    let app = router(state.clone(), web);
    let draining = {
        let state = state.clone();
        async move {
            shutdown.await;
            info!("shutting down: draining sessions");
            state.phase.send_replace(Phase::Draining);
        }
    };
    // Poses are small, frequent and late if Nagle's algorithm holds them
    // back for the peer's delayed ACK (up to 40 ms on Linux).
    let listener = listener.tap_io(|tcp| {
        if let Err(error) = tcp.set_nodelay(true) {
            warn!(%error, "cannot set TCP_NODELAY");
        }
    });
    axum::serve(
        listener,
        app.into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(draining)
    .await?;
    wait_for_sessions(&state).await;
    info!("stopped");
    Ok(())
}

/// Every engine tick goes to the metrics and, if full, to the pricing of
/// sessions for admission.
struct TickObservers {
    metrics: Arc<Metrics>,
    full_ticks: Arc<FullTicks>,
}

impl TickObserver for TickObservers {
    fn tick(&self, steps: usize, duration: Duration) {
        self.metrics.tick(steps, duration);
        self.full_ticks.record(steps, duration);
    }

    fn audio_applied(&self, queued: Duration) {
        self.metrics.audio_applied(queued);
    }
}

/// See `capacity::session_seconds`: the dearest model's, off the runtime's
/// threads.
async fn session_seconds(models: &Models, batch: usize) -> anyhow::Result<f64> {
    let mut dearest: f64 = 0.0;
    for served in models.iter() {
        let model = served.model.clone();
        let seconds = tokio::task::spawn_blocking(move || capacity::session_seconds(&model, batch));
        dearest = dearest.max(seconds.await??);
    }
    Ok(dearest)
}

/// Samples the server's load until the server is gone.
async fn measure_load(state: Weak<AppState>) {
    let mut every = tokio::time::interval(capacity::SAMPLE_INTERVAL);
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        every.tick().await;
        let Some(state) = state.upgrade() else {
            return;
        };
        state.load.sample(state.open_sessions());
        state.metrics.load(state.load.reading());
    }
}

impl AppState {
    fn open_sessions(&self) -> usize {
        self.config.limits.max_sessions - self.slots.available_permits()
    }

    /// Why one more session cannot be served beside `open` others, if it cannot.
    fn no_room(&self, open: usize) -> Option<session::Full> {
        let max_sessions = self.config.limits.max_sessions;
        if open >= max_sessions {
            return Some(session::Full::Sessions(max_sessions));
        }
        (!self.load.admits(open)).then(|| session::Full::Load {
            reading: self.load.reading(),
            open,
            cpus: self.load.cpus(),
            max_load: self.load.max_load(),
        })
    }

    /// A session slot, if there is room for one more session. The slot is
    /// taken first and the load judged with it counted, so that clients
    /// arriving together cannot all pass on the same count.
    fn admit_session(self: &Arc<Self>) -> Result<OwnedSemaphorePermit, session::Full> {
        let max_sessions = self.config.limits.max_sessions;
        let permit = (self.slots.clone().try_acquire_owned())
            .map_err(|_| session::Full::Sessions(max_sessions))?;
        match self.no_room(self.open_sessions() - 1) {
            Some(full) => Err(full),
            None => Ok(permit),
        }
    }
}

/// Upgraded connections outlive axum's own graceful shutdown: wait for every
/// session slot to come back, closing the stragglers after the grace period.
async fn wait_for_sessions(state: &AppState) {
    let slots = state.config.limits.max_sessions as u32;
    let all_back = || state.slots.acquire_many(slots);
    if tokio::time::timeout(state.config.grace(), all_back())
        .await
        .is_ok()
    {
        return;
    }
    state.phase.send_replace(Phase::Closing);
    let patience = state.config.limits.write_timeout() + Duration::from_secs(1);
    if tokio::time::timeout(patience, all_back()).await.is_err() {
        warn!("sessions still open after the grace period; exiting anyway");
    }
}

fn router(state: Arc<AppState>, web: PathBuf) -> Router {
    Router::new()
        .route("/v1/stream", get(stream))
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text))
        .route("/v1/model", get(model_description))
        .fallback_service(ServeDir::new(web))
        .with_state(state)
}

#[derive(Debug, Deserialize)]
struct StreamQuery {
    /// The API key, for clients that cannot set headers.
    token: Option<String>,
}

async fn stream(
    State(state): State<Arc<AppState>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    Query(query): Query<StreamQuery>,
    // Admission comes first, so that a plain request (a browser page finding
    // out why its upgrade failed) learns the refusal, not a missing upgrade.
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let admitted = admission::admit(&state.config, &headers, query.token.as_deref()).and_then(
        |()| match *state.phase.borrow() {
            Phase::Serving => Ok(()),
            _ => Err(admission::Refusal::GoingAway),
        },
    );
    if let Err(refusal) = admitted {
        info!(%peer, reason = refusal.reason(), "connection refused");
        state.metrics.rejected(refusal.reason());
        return admission::share_with_page(&state.config, &headers, refusal.into_response());
    }
    let upgrade = match upgrade {
        Ok(upgrade) => upgrade,
        Err(rejection) => return rejection.into_response(),
    };
    let limits = &state.config.limits;
    let upgrade = upgrade
        .max_message_size(limits.max_message_bytes)
        .max_frame_size(limits.max_message_bytes);
    match state.admit_session() {
        Ok(permit) => upgrade.on_upgrade(move |socket| session::serve(socket, state, permit, peer)),
        Err(full) => {
            upgrade.on_upgrade(move |socket| session::refuse_full(socket, state, peer, full))
        }
    }
}

async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let phase = *state.phase.borrow();
    if phase != Phase::Serving {
        return (StatusCode::SERVICE_UNAVAILABLE, "draining\n").into_response();
    }
    if state.no_room(state.open_sessions()).is_some() {
        return (StatusCode::SERVICE_UNAVAILABLE, "full\n").into_response();
    }
    "ready\n".into_response()
}

async fn metrics_text(State(state): State<Arc<AppState>>) -> Response {
    let content_type = "application/openmetrics-text; version=1.0.0; charset=utf-8";
    (
        [(header::CONTENT_TYPE, content_type)],
        state.metrics.render(),
    )
        .into_response()
}

async fn model_description(State(state): State<Arc<AppState>>, headers: HeaderMap) -> Response {
    let body = state.models.description().to_string();
    let response = ([(header::CONTENT_TYPE, "application/json")], body).into_response();
    admission::share_with_page(&state.config, &headers, response)
}

/// The web/ folder beside the binary, else the source tree's.
fn web_dir(configured: Option<&Path>) -> PathBuf {
    if let Some(dir) = configured {
        return dir.to_path_buf();
    }
    let mut candidates = crate::install::candidates("web");
    let source_tree = candidates
        .pop()
        .expect("the source tree is always a candidate");
    candidates
        .into_iter()
        .find(|dir| dir.is_dir())
        .unwrap_or(source_tree)
}

fn instance_id() -> String {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{:x}", (nanos as u64) ^ (std::process::id() as u64))
}
