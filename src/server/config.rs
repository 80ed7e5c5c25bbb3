//! The server's configuration: every flag of `recell serve`, each also read
//! from a `RECELL_*` environment variable, with the defaults a local run
//! wants. Durations are seconds; every limit that a client can hit is here.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, ValueEnum};

use super::models::BundleDir;
use super::targets::TargetFile;
use crate::engine::BatchPolicy;

#[derive(Debug, Clone, Args)]
pub struct ServerConfig {
    /// Address to listen on. Use 0.0.0.0:8080 to accept connections from
    /// other machines.
    #[arg(long, env = "RECELL_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// A model to serve: a bundle folder, DIR or NAME=DIR (without a name,
    /// the one in its bundle.json). Repeat the flag for several models
    /// (RECELL_BUNDLE: separated by `;`); the first is the default, and
    /// `start.model` picks another. Without it, the bundles shipped in
    /// models/ are served (default, low-latency).
    #[arg(
        long = "bundle",
        env = "RECELL_BUNDLE",
        value_delimiter = ';',
        value_parser = BundleDir::parse
    )]
    pub bundles: Vec<BundleDir>,
    /// The folder served at / (the browser demo). Default: web/ beside the
    /// binary or in the source tree.
    #[arg(long, env = "RECELL_WEB")]
    pub web: Option<PathBuf>,
    /// Inference threads; each batches the steps of its sessions.
    #[arg(long, env = "RECELL_ENGINE_THREADS", default_value_t = 1)]
    pub engine_threads: usize,
    /// The most sessions one engine tick steps (those waiting longest), and
    /// the batch a due step may wait for. 8 fills a tile of tract's AVX2
    /// kernel; benches/BENCHMARKS.md says how to choose it for a CPU.
    #[arg(long, env = "RECELL_MAX_BATCH", default_value_t = BatchPolicy::default().max_batch)]
    pub max_batch: usize,
    /// Milliseconds a due step may wait for other sessions' steps to join
    /// its batch; it waits only when steps fall due fast enough to fill half
    /// of it in time, so a lightly loaded server steps at once (0: never wait).
    #[arg(long, env = "RECELL_BATCH_WINDOW_MS", default_value_t = default_batch_window_ms())]
    pub batch_window_ms: f64,
    /// API keys that may open sessions (comma-separated). None: no key is
    /// asked for. Clients send `Authorization: Bearer KEY`, or `?token=KEY`
    /// where they cannot set headers (browsers).
    #[arg(
        long = "api-keys",
        env = "RECELL_API_KEYS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_keys: Vec<String>,
    /// Origins (scheme://host[:port]) whose pages may open sessions, besides
    /// the server's own; `*` allows any. Clients that send no Origin header
    /// (anything but a browser) are not affected.
    #[arg(
        long = "allowed-origins",
        env = "RECELL_ALLOWED_ORIGINS",
        value_delimiter = ','
    )]
    pub allowed_origins: Vec<String>,
    /// Log format on stderr.
    #[arg(long, env = "RECELL_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Seconds that sessions get to finish after SIGTERM or SIGINT.
    #[arg(long, env = "RECELL_GRACE_SECONDS", default_value_t = 10.0, value_parser = positive_seconds)]
    pub grace_seconds: f64,
    /// A rig that sessions may name as their `target`: NAME=RIG or
    /// NAME=RIG,MAP (a BVH, glTF/GLB or JSON skeleton file, and a joint map
    /// JSON file; without one the map is found from the joint names). Repeat
    /// the flag for several rigs (RECELL_TARGETS: separated by `;`). Without
    /// it, the rigs shipped in models/rigs are offered (mixamo-blender,
    /// mixamo-tpose, unity-apose).
    #[arg(
        long = "target",
        env = "RECELL_TARGETS",
        value_delimiter = ';',
        value_parser = TargetFile::parse
    )]
    pub targets: Vec<TargetFile>,
    #[command(flatten)]
    pub limits: Limits,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// The smallest outbound queue: the last engine tick of a stream releases
/// the poses still held by the overlap and smoothing windows (up to 7)
/// together with the warnings and the end.
pub const MIN_OUTBOUND_QUEUE: usize = 16;

/// What one client may do.
#[derive(Debug, Clone, Args)]
pub struct Limits {
    /// Sessions served at once; one more is refused with `server_full`. A
    /// ceiling on memory (about 0.65 MB a session), not on CPU: admission by
    /// load (`--max-cpu-load`) is what keeps the admitted sessions on time,
    /// and one fast core holds over 128 (benches/BENCHMARKS.md).
    #[arg(long, env = "RECELL_MAX_SESSIONS", default_value_t = 1024)]
    pub max_sessions: usize,
    /// Admission by measured load: a new session is refused with
    /// `server_full` (and `/readyz` answers 503) when the load measured now,
    /// plus what each session not yet in it adds (its row of a full tick: the
    /// engine's recent full ticks, or one timed at startup until there are
    /// enough), would load the CPUs the server may use beyond this fraction.
    /// 0 turns it off.
    #[arg(long, env = "RECELL_MAX_CPU_LOAD", default_value_t = 0.7)]
    pub max_cpu_load: f64,
    /// Largest WebSocket message accepted, in bytes.
    #[arg(long, env = "RECELL_MAX_MESSAGE_BYTES", default_value_t = 1 << 20)]
    pub max_message_bytes: usize,
    /// Most audio one session may send, in seconds.
    #[arg(long, env = "RECELL_MAX_SESSION_SECONDS", default_value_t = 3600.0, value_parser = positive_seconds)]
    pub max_session_seconds: f64,
    /// A session that sends nothing (no start, audio, words or end) for this
    /// many seconds is closed; after `end` it no longer applies.
    #[arg(long, env = "RECELL_IDLE_TIMEOUT_SECONDS", default_value_t = 30.0, value_parser = positive_seconds)]
    pub idle_timeout_seconds: f64,
    /// Seconds between the server's keepalive pings.
    #[arg(long, env = "RECELL_PING_SECONDS", default_value_t = 15.0, value_parser = positive_seconds)]
    pub ping_seconds: f64,
    /// Under `realtime` pacing, how far the audio received may run ahead of
    /// the wall clock, in seconds.
    #[arg(long, env = "RECELL_MAX_AUDIO_LEAD_SECONDS", default_value_t = 5.0, value_parser = positive_seconds)]
    pub max_audio_lead_seconds: f64,
    /// Audio a session may send ahead of its poses, in seconds: beyond it
    /// the server stops reading that connection until the model catches up,
    /// so a client streaming faster than real time is slowed down by TCP
    /// instead of queueing unbounded work.
    #[arg(long, env = "RECELL_MAX_BUFFERED_SECONDS", default_value_t = 10.0, value_parser = positive_seconds)]
    pub max_buffered_seconds: f64,
    /// Messages computed but not yet written to a session's socket; a client
    /// that lets more pile up is closed with `slow_reader`. At least 16.
    #[arg(long, env = "RECELL_OUTBOUND_QUEUE", default_value_t = 256)]
    pub outbound_queue: usize,
    /// Seconds one message may take to be written before the client counts
    /// as a slow reader.
    #[arg(long, env = "RECELL_WRITE_TIMEOUT_SECONDS", default_value_t = 5.0, value_parser = positive_seconds)]
    pub write_timeout_seconds: f64,
    /// Lowest sample rate accepted in `start`, in Hz.
    #[arg(long, env = "RECELL_MIN_SAMPLE_RATE", default_value_t = 8000)]
    pub min_sample_rate: u32,
    /// Highest sample rate accepted in `start`, in Hz.
    #[arg(long, env = "RECELL_MAX_SAMPLE_RATE", default_value_t = 192_000)]
    pub max_sample_rate: u32,
    /// Most interleaved channels accepted in `start`.
    #[arg(long, env = "RECELL_MAX_CHANNELS", default_value_t = 8)]
    pub max_channels: u16,
    /// Longest word accepted, in characters.
    #[arg(long, env = "RECELL_MAX_WORD_CHARACTERS", default_value_t = 100)]
    pub max_word_characters: usize,
    /// Most words a session may hold ahead of the frames computed.
    #[arg(long, env = "RECELL_MAX_PENDING_WORDS", default_value_t = 10_000)]
    pub max_pending_words: usize,
    /// Most joints of a skeleton that a client sends as its `target`.
    #[arg(long, env = "RECELL_MAX_TARGET_JOINTS", default_value_t = 256)]
    pub max_target_joints: usize,
}

impl Limits {
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.idle_timeout_seconds)
    }

    pub fn ping_interval(&self) -> Duration {
        Duration::from_secs_f64(self.ping_seconds)
    }

    pub fn write_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.write_timeout_seconds)
    }

    /// Problems that make the configuration unusable.
    pub fn check(&self) -> Result<(), String> {
        let rates = crate::audio::SAMPLE_RATE_RANGE;
        let problems = [
            (
                self.max_sessions == 0,
                "--max-sessions must be at least 1".to_string(),
            ),
            (
                !(0.0..=1.0).contains(&self.max_cpu_load),
                format!(
                    "--max-cpu-load {} must lie within 0..=1 (a share of the CPUs; 0 is off)",
                    self.max_cpu_load
                ),
            ),
            (
                self.outbound_queue < MIN_OUTBOUND_QUEUE,
                format!(
                    "--outbound-queue must be at least {MIN_OUTBOUND_QUEUE} (the end of a stream \
                     releases several poses at once)"
                ),
            ),
            (
                self.max_target_joints == 0,
                "--max-target-joints must be at least 1".to_string(),
            ),
            (
                self.max_channels == 0,
                "--max-channels must be at least 1".to_string(),
            ),
            (
                self.max_message_bytes < 64,
                "--max-message-bytes must be at least 64 (a start message must fit)".to_string(),
            ),
            (
                !rates.contains(&self.min_sample_rate)
                    || !rates.contains(&self.max_sample_rate)
                    || self.min_sample_rate > self.max_sample_rate,
                format!(
                    "--min-sample-rate {} and --max-sample-rate {} must lie within {}..={} Hz, in order",
                    self.min_sample_rate,
                    self.max_sample_rate,
                    rates.start(),
                    rates.end()
                ),
            ),
        ];
        match problems.into_iter().find(|(bad, _)| *bad) {
            Some((_, problem)) => Err(problem),
            None => Ok(()),
        }
    }
}

impl ServerConfig {
    /// The configuration that `recell serve FLAGS...` would have (environment
    /// variables included), for embedding the server and for tests.
    pub fn from_flags<I, T>(flags: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        #[derive(clap::Parser)]
        struct Flags {
            #[command(flatten)]
            config: ServerConfig,
        }
        let program = std::iter::once(std::ffi::OsString::from("recell serve"));
        let flags = program.chain(flags.into_iter().map(Into::into));
        <Flags as clap::Parser>::try_parse_from(flags).map(|f| f.config)
    }

    pub fn batching(&self) -> BatchPolicy {
        BatchPolicy {
            max_batch: self.max_batch,
            window: Duration::from_secs_f64(self.batch_window_ms / 1000.0),
        }
    }

    pub fn grace(&self) -> Duration {
        Duration::from_secs_f64(self.grace_seconds)
    }

    pub fn check(&self) -> Result<(), String> {
        if self.engine_threads == 0 {
            return Err("--engine-threads must be at least 1".into());
        }
        if self.max_batch == 0 {
            return Err("--max-batch must be at least 1".into());
        }
        if !(0.0..=1000.0).contains(&self.batch_window_ms) {
            return Err(format!(
                "--batch-window-ms {} must lie within 0..=1000",
                self.batch_window_ms
            ));
        }
        if self.api_keys.iter().any(|k| k.trim().is_empty()) {
            return Err("--api-keys holds an empty key".into());
        }
        self.limits.check()
    }
}

fn default_batch_window_ms() -> f64 {
    BatchPolicy::default().window.as_secs_f64() * 1000.0
}

fn positive_seconds(text: &str) -> Result<f64, String> {
    let seconds: f64 = text
        .parse()
        .map_err(|_| format!("{text:?} is not a number of seconds"))?;
    if seconds.is_finite() && seconds > 0.0 && seconds < 1e9 {
        Ok(seconds)
    } else {
        Err(format!("{text} s: must be a positive number of seconds"))
    }
}
