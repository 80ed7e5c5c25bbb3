//! The `recell` command line: flags (clap, each also readable from an
//! environment variable) and the commands behind them. Errors are turned into
//! one readable message per failure by `main`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::array::Matrix;
use crate::audio::{MfccConfig, read_wav};
use crate::client::load::{LoadPlan, Progress as LoadProgress};
use crate::client::stream::{Audio, StreamPlan};
use crate::dataset::{self, Progress};
use crate::error::{FileError, create_file};
use crate::features::SpeechFeatures;
use crate::model::{DEFAULT_BATCH_SIZES, Model, default_bundle_dir};
use crate::motion::kinematics::joint_positions;
use crate::motion::pose::{frame_from_pose_features, pose_feature_count};
use crate::motion::{Motion, load_skeleton};
use crate::server::{LogFormat, ServerConfig};
use crate::stream::{self, Pose, RotationFormat};
use crate::text::{Vocabulary, WordSpan, read_transcript};

#[derive(Debug, Parser)]
#[command(
    name = "recell",
    version,
    about = "Real-time speech-driven gesture server (ReCell model, GENEA 2022 skeleton)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The microphone flags of `recell stream` (they need a recell built with
/// the cargo feature `mic`).
#[derive(Debug, Clone, clap::Args)]
pub struct MicArgs {
    /// Stream the microphone instead of a file.
    #[arg(long, conflicts_with = "audio")]
    mic: bool,
    /// The input device: an id as --list-devices prints it (host:device;
    /// any cpal host, e.g. alsa:hw:0,0), or the id or name of a device of
    /// the default host. Default: the default input device.
    #[arg(long, requires = "mic", env = "RECELL_MIC_DEVICE")]
    device: Option<String>,
    /// List the input devices of the default host (PulseAudio where it
    /// runs, else ALSA) and exit.
    #[arg(long)]
    list_devices: bool,
    /// Stop after this many seconds of captured audio (default: at Ctrl-C).
    #[arg(long, requires = "mic")]
    duration: Option<f64>,
    /// Also write the audio sent (mono, 32-bit float WAV at --send-rate).
    #[arg(long, requires = "mic")]
    record: Option<PathBuf>,
    /// Rate the captured audio is resampled to before it is sent, Hz. The
    /// default is the default model's feature rate, so the server need not
    /// resample.
    #[arg(long, default_value_t = 24_000, requires = "mic")]
    send_rate: u32,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Compute the model's speech features of one recording and write them as
    /// a float32 .npy of shape (frames, 26 MFCC + text columns), one frame per
    /// 1/30 s of audio.
    Features {
        /// The recording: a WAV file (8/16/24/32-bit integer or 32-bit float
        /// PCM, any rate, any channel count; channels are mixed down).
        audio: PathBuf,
        /// Word timings: a GENEA transcript (.tsv: start, end, text per line)
        /// or a Praat TextGrid with a "word" tier. Without it the text columns
        /// are all zero (no transcript).
        #[arg(long, env = "RECELL_WORDS")]
        words: Option<PathBuf>,
        /// The symbol vocabulary (JSON, as `recell dataset` writes it to
        /// vocab.json). Default: space, apostrophe, hyphen, digits and a-z.
        #[arg(long, env = "RECELL_VOCAB")]
        vocab: Option<PathBuf>,
        /// Where to write the .npy file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Convert a GENEA-2022-layout folder (trn/ and val/, each with wav/, tsv/,
    /// bvh/) into training arrays: for every clip <split>/<name>.speech.npy
    /// and <split>/<name>.pose.npy (frame-aligned), plus vocab.json (built on
    /// trn/) and manifest.json (skeleton, channel names, clip lengths).
    Dataset {
        /// The GENEA folder.
        genea_dir: PathBuf,
        /// The output folder (created if needed).
        #[arg(short, long)]
        output: PathBuf,
        /// Print only warnings and the summary, not a line per clip.
        #[arg(short, long)]
        quiet: bool,
    },
    /// Describe a BVH file: joints, channels, frames, frame rate, duration.
    BvhInfo {
        /// The BVH file.
        file: PathBuf,
    },
    /// Write a BVH file from a float32/float64 .npy of frames: either raw
    /// channel values or pose features as `recell dataset` writes them.
    #[command(group = clap::ArgGroup::new("frames").required(true))]
    BvhWrite {
        /// The skeleton: a skeleton .json (as ../shared/reference/genea2022-skeleton.json)
        /// or any BVH file whose hierarchy to use.
        #[arg(long)]
        skeleton: PathBuf,
        /// Channel values, shape (frames, channels), in the skeleton's MOTION
        /// column order (centimetres and degrees, as BVH holds them).
        #[arg(long, group = "frames")]
        channels: Option<PathBuf>,
        /// Pose features, shape (frames, 3 + 3 x joints): the root position,
        /// then a rotation vector (radians) per joint. Rotations become Euler
        /// angles in each joint's channel order; other position channels take
        /// the skeleton's offsets.
        #[arg(long, group = "frames")]
        pose_features: Option<PathBuf>,
        /// Frames per second of the motion.
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Where to write the BVH file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Generate the poses of a recording offline with a model bundle: a BVH
    /// on the bundle's skeleton, or JSON lines (one `pose` message per frame,
    /// exactly as the server sends them). The same code as a live stream,
    /// fed all at once.
    Generate {
        /// The recording: a WAV file (any rate, any channel count).
        audio: PathBuf,
        /// Word timings (.tsv or .TextGrid). Without them the model is told
        /// there is no transcript.
        #[arg(long, env = "RECELL_WORDS")]
        words: Option<PathBuf>,
        /// The model bundle folder. Default: the default model (models/default
        /// beside the binary or in the source tree).
        #[arg(long, env = "RECELL_BUNDLE")]
        bundle: Option<PathBuf>,
        /// Output format; by default, jsonl for a .jsonl file, else bvh.
        #[arg(long, value_enum)]
        format: Option<OutputFormat>,
        /// Rotation format of the JSON lines.
        #[arg(long, default_value = "euler_zxy_deg", value_parser = parse_rotation)]
        rotation: RotationFormat,
        /// Where to write the poses.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Serve the model: WebSocket streams at /v1/stream (proto/PROTOCOL.md),
    /// health, readiness, metrics and model info over HTTP, the web demo at /.
    /// Stops on SIGTERM or SIGINT after letting sessions finish.
    Serve {
        #[command(flatten)]
        config: ServerConfig,
        /// Check the configuration and load the model, then exit.
        #[arg(long)]
        check: bool,
    },
    /// Stream a recording or the microphone to a server and save the poses it
    /// sends back. A recording goes at real-time pace in 20 ms chunks (as a
    /// live source would) or as fast as the server takes it; the microphone
    /// (--mic) goes as it is captured, until --duration or Ctrl-C. Shows
    /// progress and the added latency as it goes.
    Stream {
        /// The recording: a WAV file (any rate, any channel count).
        #[arg(required_unless_present_any = ["mic", "list_devices"])]
        audio: Option<PathBuf>,
        /// Its words (.tsv or .TextGrid), sent before the audio.
        #[arg(long, conflicts_with = "mic")]
        words: Option<PathBuf>,
        /// The server's stream URL.
        #[arg(
            long,
            env = "RECELL_URL",
            default_value = "ws://127.0.0.1:8080/v1/stream"
        )]
        url: String,
        /// How fast the audio is sent. realtime: 20 ms of audio every 20 ms;
        /// fastest: as fast as the server reads it. (Poses come as soon as
        /// they are computed either way.)
        #[arg(long, value_enum, default_value = "realtime", conflicts_with = "mic")]
        send_speed: crate::client::stream::SendSpeed,
        /// Write the poses as BVH on the server's skeleton.
        #[arg(long)]
        bvh: Option<PathBuf>,
        /// Write the poses as JSON lines (one `pose` message per frame).
        #[arg(long)]
        jsonl: Option<PathBuf>,
        /// Rotation format of the JSON lines.
        #[arg(long, default_value = "euler_zxy_deg", value_parser = parse_rotation)]
        rotation: RotationFormat,
        /// API key, sent as `Authorization: Bearer KEY`.
        #[arg(long, env = "RECELL_API_KEY", hide_env_values = true)]
        api_key: Option<String>,
        #[command(flatten)]
        mic: MicArgs,
    },
    /// Load-test a server: concurrent sessions stream a WAV at real-time pace
    /// in 20 ms chunks; reports the latency the server adds per frame
    /// (p50/p90/p99/max), late, missing and duplicated frames, errors and
    /// refusals.
    Load {
        /// The server's stream URL.
        #[arg(
            long,
            env = "RECELL_URL",
            default_value = "ws://127.0.0.1:8080/v1/stream"
        )]
        url: String,
        /// Concurrent sessions (with --ramp: the first count tried).
        #[arg(long, default_value_t = 10)]
        sessions: usize,
        /// Seconds each session streams.
        #[arg(long, default_value_t = 30.0)]
        duration: f64,
        /// The speech to stream (a WAV file; looped to fill the duration).
        #[arg(long, default_value = "tests/data/speech/mary.wav")]
        wav: PathBuf,
        /// Its words (.tsv or .TextGrid), sent with each loop.
        #[arg(long)]
        words: Option<PathBuf>,
        /// Find the largest session count that keeps p99 under 33 ms with
        /// nothing lost: double from --sessions, then bisect.
        #[arg(long)]
        ramp: bool,
        /// Write the report (with --ramp: every run) as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// API key, sent as `Authorization: Bearer KEY`.
        #[arg(long, env = "RECELL_API_KEY", hide_env_values = true)]
        api_key: Option<String>,
    },
    /// Measure inference on one thread: per-tick time of the graphs and of
    /// the whole session pipeline at each batch size, and the real-time
    /// sessions per core that follow (benches/BENCHMARKS.md).
    Bench {
        /// The model bundle folder. Default: the default model.
        #[arg(long, env = "RECELL_BUNDLE")]
        bundle: Option<PathBuf>,
        /// Speech to feed the pipeline measurement (a WAV file).
        #[arg(long, default_value = "tests/data/speech/mary.wav")]
        speech: PathBuf,
        /// Batch sizes to measure, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32,64,128")]
        batches: Vec<usize>,
        /// Seconds of measurement per batch size and kind.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
    },
    /// Compute world joint positions of every frame of a BVH file (forward
    /// kinematics) and write them as a float32 .npy of shape (frames, 3 x joints):
    /// x, y, z of each joint in the file's joint order, in the file's units.
    Positions {
        /// The BVH file.
        file: PathBuf,
        /// Where to write the .npy file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Features {
            audio,
            words,
            vocab,
            output,
        } => features(&audio, words.as_deref(), vocab.as_deref(), &output),
        Command::Dataset {
            genea_dir,
            output,
            quiet,
        } => convert_dataset(&genea_dir, &output, quiet),
        Command::BvhInfo { file } => bvh_info(&file),
        Command::BvhWrite {
            skeleton,
            channels,
            pose_features,
            fps,
            output,
        } => {
            let frames = match (channels, pose_features) {
                (Some(path), _) => FrameSource::Channels(path),
                (None, Some(path)) => FrameSource::PoseFeatures(path),
                (None, None) => unreachable!("clap requires one of --channels and --pose-features"),
            };
            bvh_write(&skeleton, &frames, fps, &output)
        }
        Command::Positions { file, output } => positions(&file, &output),
        Command::Serve { config, check } => serve(config, check),
        Command::Stream {
            audio,
            words,
            url,
            send_speed,
            bvh,
            jsonl,
            rotation,
            api_key,
            mic,
        } => {
            let outputs = StreamOutputs { bvh, jsonl };
            if mic.list_devices {
                return list_input_devices();
            }
            let words = words.as_deref().map(read_transcript).transpose()?;
            let plan = |sample_rate| StreamPlan {
                url,
                api_key,
                sample_rate,
                words,
                rotation,
            };
            if mic.mic {
                return stream_microphone(plan(mic.send_rate), &mic, &outputs);
            }
            let audio = audio.expect("clap requires AUDIO without --mic");
            let pcm = read_wav(&audio)?;
            let plan = plan(pcm.sample_rate);
            let audio = Audio::Recording {
                samples: pcm.samples,
                speed: send_speed,
            };
            stream_and_save(&async_runtime()?, &plan, audio, &outputs)
        }
        Command::Load {
            url,
            sessions,
            duration,
            wav,
            words,
            ramp,
            json,
            api_key,
        } => {
            let plan = load_plan(url, sessions, duration, &wav, words.as_deref(), api_key)?;
            load(plan, ramp, json.as_deref())
        }
        Command::Bench {
            bundle,
            speech,
            batches,
            seconds,
        } => bench(bundle.as_deref(), &speech, &batches, seconds),
        Command::Generate {
            audio,
            words,
            bundle,
            format,
            rotation,
            output,
        } => {
            let format = format.unwrap_or(OutputFormat::for_path(&output));
            let input = GenerateInput {
                audio: &audio,
                words: words.as_deref(),
                bundle: bundle.as_deref(),
            };
            generate_poses(&input, format, rotation, &output)
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OutputFormat {
    Bvh,
    Jsonl,
}

impl OutputFormat {
    fn for_path(path: &Path) -> Self {
        let jsonl = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("jsonl"));
        if jsonl { Self::Jsonl } else { Self::Bvh }
    }
}

fn parse_rotation(name: &str) -> Result<RotationFormat, String> {
    RotationFormat::parse(name).ok_or_else(|| {
        let known: Vec<&str> = RotationFormat::ALL.iter().map(|f| f.name()).collect();
        format!(
            "unknown rotation format {name:?}; expected one of {}",
            known.join(", ")
        )
    })
}

struct GenerateInput<'a> {
    audio: &'a Path,
    words: Option<&'a Path>,
    bundle: Option<&'a Path>,
}

fn generate_poses(
    input: &GenerateInput,
    format: OutputFormat,
    rotation: RotationFormat,
    output: &Path,
) -> anyhow::Result<()> {
    let model = Arc::new(Model::load(&bundle_or_default(input.bundle)?, &[1])?);
    let words = input.words.map(read_transcript).transpose()?;
    let pcm = read_wav(input.audio)?;
    let generation = stream::generate(&model, &pcm, words.as_deref(), rotation)
        .with_context(|| format!("generating poses for {}", input.audio.display()))?;
    for warning in &generation.warnings {
        eprintln!("warning ({}): {}", warning.code.name(), warning.message);
    }
    match format {
        OutputFormat::Bvh => {
            let skeleton = model.bundle.skeleton.clone();
            let frames = generation
                .poses
                .iter()
                .flat_map(|p| frame_from_pose_features(&skeleton, &p.features))
                .collect();
            Motion::new(skeleton, 1.0 / model.bundle.fps, frames).write(output)?;
        }
        OutputFormat::Jsonl => write_jsonl(&generation.poses, output)?,
    }
    eprintln!(
        "{}: {:.2} s of audio -> {} frames at {} fps ({}) in {}",
        input.audio.display(),
        generation.summary.audio_seconds,
        generation.summary.frames,
        model.bundle.fps,
        model.bundle.name,
        output.display()
    );
    Ok(())
}

fn serve(config: ServerConfig, check: bool) -> anyhow::Result<()> {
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

/// The exit status of `recell stream` when a server shutdown cut the stream
/// short (0: completed, 1: failed).
pub const CUT_SHORT_STATUS: u8 = 3;

/// `recell stream` saved the poses of a stream that a server shutdown ended
/// early (`going_away`): not a failure, not a complete stream either.
#[derive(Debug, thiserror::Error)]
#[error(
    "the server shut down during the stream: {frames} frames for the {audio_seconds:.2} s of audio \
     it received were saved"
)]
pub struct CutShort {
    pub frames: usize,
    pub audio_seconds: f64,
}

/// Where `recell stream` writes the poses.
struct StreamOutputs {
    bvh: Option<PathBuf>,
    jsonl: Option<PathBuf>,
}

impl StreamOutputs {
    /// Where the poses went, or that they went nowhere.
    fn describe(&self) -> String {
        let saved: Vec<String> = [&self.bvh, &self.jsonl]
            .into_iter()
            .flatten()
            .map(|path| path.display().to_string())
            .collect();
        if saved.is_empty() {
            "poses not saved (give --bvh FILE or --jsonl FILE to keep them)".into()
        } else {
            format!("poses saved to {}", saved.join(" and "))
        }
    }
}

/// `n` and the noun, plural unless one.
fn count(n: u64, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}

/// Streams, with a status line every second, writes the outputs and prints
/// a summary.
fn stream_and_save(
    runtime: &tokio::runtime::Runtime,
    plan: &StreamPlan,
    audio: Audio,
    outputs: &StreamOutputs,
) -> anyhow::Result<()> {
    let mut last_report = std::time::Instant::now();
    let streamed = runtime.block_on(crate::client::stream::stream(plan, audio, |status| {
        if last_report.elapsed() >= std::time::Duration::from_secs(1) {
            last_report = std::time::Instant::now();
            let latency = status.latency.map_or(String::new(), |l| {
                format!(", added latency {:.1} ms", l.as_secs_f64() * 1e3)
            });
            eprintln!("{}{latency}", count(status.frames, "frame"));
        }
    }))?;
    for warning in &streamed.warnings {
        eprintln!("warning ({warning})");
    }
    if let Some(path) = &outputs.jsonl {
        write_jsonl(&streamed.poses, path)?;
    }
    if let Some(path) = &outputs.bvh {
        let frames = streamed
            .poses
            .iter()
            .flat_map(|p| frame_from_pose_features(&streamed.skeleton, &p.features))
            .collect();
        Motion::new(streamed.skeleton.clone(), 1.0 / streamed.fps, frames).write(path)?;
    }
    let mut latencies = streamed.latencies.clone();
    latencies.sort_by(f64::total_cmp);
    let at = |q: f64| crate::client::quantile(&latencies, q);
    let latency = match (at(0.5), at(0.99), latencies.last()) {
        (Some(p50), Some(p99), Some(max)) => format!(
            "; added latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            p50 * 1e3,
            p99 * 1e3,
            max * 1e3
        ),
        _ => String::new(),
    };
    eprintln!(
        "streamed {:.2} s of audio: {}, {}{latency}",
        streamed.audio_seconds,
        count(streamed.poses.len() as u64, "frame"),
        count(streamed.warnings.len() as u64, "warning"),
    );
    eprintln!("{}", outputs.describe());
    if streamed.cut_short {
        return Err(CutShort {
            frames: streamed.poses.len(),
            audio_seconds: streamed.audio_seconds,
        }
        .into());
    }
    Ok(())
}

#[cfg(not(feature = "mic"))]
const NO_MIC: &str = "this recell was built without microphone support: \
                      build it with `cargo build --release --features mic`";

#[cfg(not(feature = "mic"))]
fn list_input_devices() -> anyhow::Result<()> {
    anyhow::bail!(NO_MIC)
}

#[cfg(not(feature = "mic"))]
fn stream_microphone(_: StreamPlan, _: &MicArgs, _: &StreamOutputs) -> anyhow::Result<()> {
    anyhow::bail!(NO_MIC)
}

#[cfg(feature = "mic")]
fn list_input_devices() -> anyhow::Result<()> {
    let devices = crate::client::mic::input_devices()?;
    if devices.is_empty() {
        println!("no input devices");
    }
    for device in devices {
        let default = if device.is_default { " (default)" } else { "" };
        println!(
            "{}{default}\n    {}; {}",
            device.id, device.name, device.config
        );
    }
    Ok(())
}

/// `recell stream --mic`: captures until --duration or Ctrl-C, then lets
/// the server finish the poses of what was sent.
#[cfg(feature = "mic")]
fn stream_microphone(
    plan: StreamPlan,
    args: &MicArgs,
    outputs: &StreamOutputs,
) -> anyhow::Result<()> {
    use crate::client::mic;
    let duration = args.duration.map(duration_flag).transpose()?;
    let options = mic::MicOptions {
        device: args.device.clone(),
        send_rate: args.send_rate,
        duration,
        record: args.record.clone(),
    };
    let runtime = async_runtime()?;
    let (capture, chunks) = mic::start(options)?;
    let opened = &capture.opened;
    eprintln!(
        "capturing from {} ({} ch, {} Hz, {}), sending mono at {} Hz; Ctrl-C ends the stream",
        opened.device, opened.channels, opened.sample_rate, opened.sample_format, args.send_rate
    );
    let stopper = capture.stopper();
    runtime.spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("stopping: waiting for the poses of the audio sent (Ctrl-C again quits)");
            stopper.stop();
            if tokio::signal::ctrl_c().await.is_ok() {
                std::process::exit(130);
            }
        }
    });
    let streamed = stream_and_save(&runtime, &plan, Audio::Live(chunks), outputs);
    // A failed session dropped the chunk receiver, which stops the capture.
    let captured = capture.finish();
    streamed?;
    let captured = captured?;
    eprintln!("captured {:.2} s from the microphone", captured.seconds);
    anyhow::ensure!(
        captured.dropped_frames == 0,
        "{} captured frames were lost: the capture fell more than 2 s behind",
        captured.dropped_frames
    );
    Ok(())
}

/// The `--duration` of `recell load` and `recell stream --mic`.
fn duration_flag(seconds: f64) -> anyhow::Result<std::time::Duration> {
    anyhow::ensure!(
        seconds.is_finite() && seconds > 0.0,
        "--duration must be a positive number of seconds, not {seconds}"
    );
    Ok(std::time::Duration::from_secs_f64(seconds))
}

fn load_plan(
    url: String,
    sessions: usize,
    duration: f64,
    wav: &Path,
    words: Option<&Path>,
    api_key: Option<String>,
) -> anyhow::Result<LoadPlan> {
    anyhow::ensure!(sessions > 0, "--sessions must be at least 1");
    let duration = duration_flag(duration)?;
    let pcm = read_wav(wav)?;
    let samples = pcm
        .samples
        .iter()
        .map(|s| (s.clamp(-1.0, 1.0) * 32767.0).round() as i16)
        .collect();
    Ok(LoadPlan {
        url,
        api_key,
        sessions,
        duration,
        samples: Arc::new(samples),
        sample_rate: pcm.sample_rate,
        words: words.map(read_transcript).transpose()?.map(Arc::new),
        chunk: std::time::Duration::from_millis(20),
    })
}

fn load(plan: LoadPlan, ramp: bool, json: Option<&Path>) -> anyhow::Result<()> {
    let runtime = async_runtime()?;
    let output = runtime.block_on(async {
        if ramp {
            let (largest, runs) = crate::client::load::ramp(&plan, 1, |report| {
                eprintln!("{}", report.summary_line());
            })
            .await;
            match largest {
                Some(n) => eprintln!("largest session count holding p99 < 33 ms: {n}"),
                None => eprintln!("no session count held p99 < 33 ms"),
            }
            serde_json::json!({"largest_holding": largest, "runs": runs})
        } else {
            let progress = Arc::new(LoadProgress::default());
            let ticker = tokio::spawn(report_progress(progress.clone(), plan.sessions));
            let report = crate::client::load::run(&plan, progress).await;
            ticker.abort();
            eprintln!("{}", report.summary_line());
            serde_json::to_value(&report).expect("a report serialises")
        }
    });
    if let Some(path) = json {
        std::fs::write(path, format!("{output:#}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// A progress line every two seconds.
async fn report_progress(progress: Arc<LoadProgress>, sessions: usize) {
    use std::sync::atomic::Ordering;
    let started = tokio::time::Instant::now();
    let mut ticks = tokio::time::interval(std::time::Duration::from_secs(2));
    ticks.tick().await;
    loop {
        ticks.tick().await;
        let frames = progress.frames.load(Ordering::Relaxed);
        let done = progress.sessions_done.load(Ordering::Relaxed);
        let live = progress.live_frames.load(Ordering::Relaxed);
        let late = progress.late_frames.load(Ordering::Relaxed);
        let max = progress.max_latency_micros.load(Ordering::Relaxed) as f64 / 1000.0;
        let seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "{seconds:5.0} s: {frames} poses ({:.0}/s), {late} of {live} live frames later than 33 ms, \
             max added latency {max:.1} ms; {done} of {sessions} sessions done",
            frames as f64 / seconds
        );
    }
}

/// The runtime of the networked commands (serve, stream, load).
fn async_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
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

fn bench(
    bundle: Option<&Path>,
    speech: &Path,
    batches: &[usize],
    seconds: f64,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        seconds.is_finite() && seconds > 0.0,
        "--seconds must be a positive number, not {seconds}"
    );
    anyhow::ensure!(
        !batches.is_empty() && !batches.contains(&0),
        "--batches must be positive numbers, not {batches:?}"
    );
    let model = Arc::new(Model::load(&bundle_or_default(bundle)?, batches)?);
    let speech = read_wav(speech)?;
    let budget = std::time::Duration::from_secs_f64(seconds);
    let mut rows = Vec::new();
    for &batch in batches {
        let graphs = crate::bench::graphs(&model, batch, budget)?;
        let pipeline = crate::bench::pipeline(&model, &speech, batch, budget)?;
        eprintln!(
            "batch {batch}: graphs {:.0} sessions/core, pipeline {:.0} sessions/core",
            graphs.sessions_per_core(model.bundle.fps),
            pipeline.sessions_per_core(model.bundle.fps)
        );
        rows.push((graphs, pipeline));
    }
    print_stdout(&crate::bench::table(model.bundle.fps, &rows))
}

/// The bundle folder named on the command line, or the default model's.
fn bundle_or_default(bundle: Option<&Path>) -> anyhow::Result<PathBuf> {
    Ok(match bundle {
        Some(dir) => dir.to_path_buf(),
        None => default_bundle_dir()?,
    })
}

fn write_jsonl(poses: &[Pose], output: &Path) -> Result<(), FileError> {
    use std::io::Write;
    let mut out = create_file(output)?;
    poses
        .iter()
        .try_for_each(|pose| writeln!(out, "{}", pose.to_json()))
        .and_then(|()| out.flush())
        .map_err(|e| FileError::io(output, e))
}

fn features(
    audio: &Path,
    words: Option<&Path>,
    vocab: Option<&Path>,
    output: &Path,
) -> anyhow::Result<()> {
    let vocabulary = match vocab {
        Some(path) => Vocabulary::load(path)?,
        None => Vocabulary::default_english(),
    };
    let words_file = words;
    let words: Vec<WordSpan> = match words {
        Some(path) => read_transcript(path)?,
        None => Vec::new(),
    };
    let unknown = vocabulary.unknown_characters(words.iter().map(|w| w.word.as_str()));
    if !unknown.is_empty() {
        let listed: String = unknown.iter().collect();
        eprintln!("warning: characters outside the vocabulary, fed as UNK: {listed:?}");
    }
    let pcm = read_wav(audio)?;
    let features = SpeechFeatures::new(MfccConfig::default(), vocabulary)?;
    let matrix = features.compute(&pcm, &words).with_context(|| {
        format!(
            "{} with {}",
            audio.display(),
            words_file.map_or("no words".into(), |p| p.display().to_string())
        )
    })?;
    matrix.write_npy(output)?;
    eprintln!(
        "{}: {:.2} s at {} Hz -> {} frames x {} features ({} MFCC + {} text) in {}",
        audio.display(),
        pcm.duration_seconds(),
        pcm.sample_rate,
        matrix.rows(),
        matrix.cols(),
        features.mfcc_config().n_mfcc,
        features.vocabulary().one_hot_width(),
        output.display()
    );
    Ok(())
}

fn convert_dataset(root: &Path, output: &Path, quiet: bool) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let mut warnings = 0;
    let manifest = dataset::convert(
        root,
        output,
        MfccConfig::default(),
        &mut |event| match event {
            Progress::Clip { done, total, clip } if !quiet => eprintln!(
                "[{done:>width$}/{total}] {}/{}: {:.1} s, {} frames",
                clip.split,
                clip.name,
                clip.audio_seconds,
                clip.frames,
                width = total.to_string().len()
            ),
            Progress::Clip { .. } => {}
            Progress::Warning(message) => {
                warnings += 1;
                eprintln!("warning: {message}");
            }
        },
    )?;
    let seconds: f64 = manifest.clips.iter().map(|c| c.audio_seconds).sum();
    eprintln!(
        "{} clips ({:.1} min of audio) -> {} in {:.1} s; {} warnings; vocabulary of {} symbols",
        manifest.clips.len(),
        seconds / 60.0,
        output.join("manifest.json").display(),
        started.elapsed().as_secs_f64(),
        warnings,
        manifest.speech_columns.text + 1
    );
    Ok(())
}

fn bvh_info(file: &Path) -> anyhow::Result<()> {
    let motion = Motion::read(file)?;
    print_stdout(&describe_motion(file, &motion))
}

fn describe_motion(file: &Path, motion: &Motion) -> String {
    use std::fmt::Write as _;
    let skeleton = &motion.skeleton;
    let end_sites = skeleton
        .joints()
        .iter()
        .filter(|j| j.end_site.is_some())
        .count();
    let mut text = String::new();
    let _ = writeln!(text, "file: {}", file.display());
    let _ = writeln!(
        text,
        "joints: {} ({} with an End Site)",
        skeleton.joints().len(),
        end_sites
    );
    let _ = writeln!(text, "channels: {}", skeleton.channel_count());
    let _ = writeln!(text, "frames: {}", motion.frame_count());
    let _ = writeln!(
        text,
        "frame time: {} s ({:.3} fps)",
        motion.frame_time,
        motion.fps()
    );
    let _ = writeln!(text, "duration: {:.3} s", motion.duration_seconds());
    let _ = writeln!(text, "hierarchy (name: channels):");
    let mut depth = vec![0usize; skeleton.joints().len()];
    for (index, joint) in skeleton.joints().iter().enumerate() {
        depth[index] = joint.parent.map_or(0, |p| depth[p] + 1);
        let channels: Vec<String> = joint.channels.iter().map(|c| c.name()).collect();
        let _ = writeln!(
            text,
            "  {}{}: {}",
            "  ".repeat(depth[index]),
            joint.name,
            channels.join(" ")
        );
    }
    text
}

/// Where `recell bvh-write` takes its frames from.
enum FrameSource {
    Channels(PathBuf),
    PoseFeatures(PathBuf),
}

fn bvh_write(skeleton: &Path, source: &FrameSource, fps: f64, output: &Path) -> anyhow::Result<()> {
    anyhow::ensure!(
        fps.is_finite() && fps > 0.0,
        "--fps must be a positive number, not {fps}"
    );
    let skeleton = load_skeleton(skeleton)?;
    let (path, expected, what) = match source {
        FrameSource::Channels(path) => (path, skeleton.channel_count(), "channels"),
        FrameSource::PoseFeatures(path) => (path, pose_feature_count(&skeleton), "pose features"),
    };
    let values = Matrix::read_npy(path)?;
    if values.cols() != expected {
        let message = format!(
            "has {} columns but the skeleton has {expected} {what}",
            values.cols()
        );
        return Err(FileError::invalid(path, message).into());
    }
    if let Some(index) = values.as_slice().iter().position(|v| !v.is_finite()) {
        let (row, col) = (index / expected, index % expected);
        let message = format!("value at frame {row}, column {col} is not a finite number");
        return Err(FileError::invalid(path, message).into());
    }
    let frames: Vec<f64> = match source {
        FrameSource::Channels(_) => values.as_slice().iter().map(|&v| f64::from(v)).collect(),
        FrameSource::PoseFeatures(_) => (0..values.rows())
            .flat_map(|row| frame_from_pose_features(&skeleton, values.row(row)))
            .collect(),
    };
    let motion = Motion::new(skeleton, 1.0 / fps, frames);
    motion.write(output)?;
    eprintln!(
        "{} frames at {fps} fps -> {}",
        values.rows(),
        output.display()
    );
    Ok(())
}

fn positions(file: &Path, output: &Path) -> anyhow::Result<()> {
    let motion = Motion::read(file)?;
    let joints = motion.skeleton.joints().len();
    let mut data = Vec::with_capacity(motion.frame_count() * joints * 3);
    for frame in 0..motion.frame_count() {
        for position in joint_positions(&motion.skeleton, motion.frame(frame)) {
            data.extend(position.to_array().map(|x| x as f32));
        }
    }
    Matrix::from_vec(motion.frame_count(), joints * 3, data).write_npy(output)?;
    Ok(())
}

/// Writes to standard output; a reader that went away (`| head`) is not an error.
fn print_stdout(text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    match stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(e).context("writing to standard output")
        }
        _ => Ok(()),
    }
}
