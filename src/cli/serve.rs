//! `recell serve`: logging, the async runtime, the model load and the
//! shutdown signals around `server::run`.

use std::sync::Arc;

use anyhow::Context;

use super::offline::bundle_or_default;
use crate::model::{DEFAULT_BATCH_SIZES, Model};
use crate::server::{LogFormat, ServerConfig};

pub(super) fn serve(config: ServerConfig, check: bool) -> anyhow::Result<()> {
    init_logging(config.log_format);
    config.check().map_err(anyhow::Error::msg)?;
    let bundle = bundle_or_default(config.bundle.as_deref())?;
    // Planning every graph for every batch size takes seconds: say so.
    tracing::info!(
        bundle = %bundle.display(),
        batch_sizes = ?DEFAULT_BATCH_SIZES,
        "loading the model and planning its graphs for each batch size"
    );
    let loading = std::time::Instant::now();
    let model = Arc::new(Model::load(&bundle, &DEFAULT_BATCH_SIZES)?);
    let name = model.bundle.name.clone();
    tracing::info!(
        model = %name,
        seconds = format!("{:.1}", loading.elapsed().as_secs_f64()),
        "model ready"
    );
    if check {
        crate::server::targets::Targets::configured(&model.bundle.skeleton, &config)?;
        println!(
            "configuration OK; model {name:?} from {} loads",
            bundle.display()
        );
        return Ok(());
    }
    let runtime = async_runtime()?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("listening on {}", config.addr))?;
        let addr = listener.local_addr()?;
        println!("recell serving model {name:?} at http://{addr}/ (stream: ws://{addr}/v1/stream)");
        crate::server::run(config, model, listener, shutdown_signal()).await
    })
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
