//! `recell serve`: logging, the async runtime, the model load and the
//! shutdown signals around `server::run`.

use anyhow::Context;

use crate::model::DEFAULT_BATCH_SIZES;
use crate::server::{BundleDir, LogFormat, NamedModel, ServerConfig};

pub(super) fn serve(config: ServerConfig, check: bool) -> anyhow::Result<()> {
    init_logging(config.log_format);
    config.check().map_err(anyhow::Error::msg)?;
    let models = load_models(&config)?;
    let names: Vec<&str> = models.iter().map(|m| m.name.as_str()).collect();
    let names = names.join(", ");
    if check {
        for named in &models {
            let skeleton = &named.model.bundle.skeleton;
            crate::server::targets::Targets::configured(skeleton, &config)
                .with_context(|| format!("model '{}'", named.name))?;
        }
        let listing: Vec<String> = (models.iter())
            .map(|m| format!("{} ({})", m.name, m.model.bundle.dir.display()))
            .collect();
        println!("configuration OK; the models load: {}", listing.join(", "));
        return Ok(());
    }
    let runtime = async_runtime()?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("listening on {}", config.addr))?;
        let addr = listener.local_addr()?;
        println!(
            "recell serving models {names} (default {}) at http://{addr}/ (stream: ws://{addr}/v1/stream)",
            models[0].name
        );
        crate::server::run(config, models, listener, shutdown_signal()).await
    })
}

/// Loads every model the configuration serves, saying how long each took
/// (planning every graph for every batch size takes seconds).
fn load_models(config: &ServerConfig) -> anyhow::Result<Vec<NamedModel>> {
    let bundles = BundleDir::configured(config)?;
    let mut models = Vec::with_capacity(bundles.len());
    for bundle in &bundles {
        tracing::info!(
            bundle = %bundle.dir.display(),
            batch_sizes = ?DEFAULT_BATCH_SIZES,
            "loading a model and planning its graphs for each batch size"
        );
        let loading = std::time::Instant::now();
        let named = NamedModel::load(bundle, &DEFAULT_BATCH_SIZES)?;
        tracing::info!(
            model = %named.name,
            latency_frames = named.model.bundle.latency_frames(),
            seconds = format!("{:.1}", loading.elapsed().as_secs_f64()),
            "model ready"
        );
        models.push(named);
    }
    Ok(models)
}

/// The runtime of the networked commands (serve, stream, load).
pub(super) fn async_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Runtime::new().context("starting the async runtime")
}

/// Completes on SIGINT (Ctrl-C) or SIGTERM.
async fn shutdown_signal() {
    let interrupt = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut terminate = signal(SignalKind::terminate()).expect("installing a SIGTERM handler");
        tokio::select! {
            _ = interrupt => {}
            _ = terminate.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = interrupt.await;
}

/// Logs on stderr, filtered by RECELL_LOG (e.g. `debug`, `recell=trace`).
fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("RECELL_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}
