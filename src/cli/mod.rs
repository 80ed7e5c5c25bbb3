//! The `recell` command line: flags (clap, each also readable from an
//! environment variable) and the dispatch to the commands behind them, which
//! live in `offline` (files in, files out), `serve` and `clients` (stream,
//! load). Errors are turned into one readable message per failure by `main`.

mod clients;
mod offline;
mod serve;

pub use clients::{CUT_SHORT_STATUS, CutShort};
use clients::{
    StreamOutputs, list_input_devices, load, load_plan, stream_and_save, stream_microphone,
};
use offline::{
    FeatureSettings, FrameSource, GenerateInput, bench, bundle_info, bvh_info, bvh_write,
    convert_dataset, features, generate_poses, positions,
};
use serve::{async_runtime, serve};

use std::path::{Path, PathBuf};

use clap::{Parser, Subcommand};

use crate::audio::{LevelConfig, MfccConfig, read_wav};
use crate::client::stream::{Audio, StreamPlan};
use crate::server::ServerConfig;
use crate::stream::RotationFormat;
use crate::text::read_transcript;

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
        /// Compute the features the way this model bundle expects them: its
        /// MFCC and level settings (`audio` in bundle.json) and its
        /// vocabulary. Without it: `recell dataset`'s defaults.
        #[arg(long, conflicts_with = "vocab")]
        bundle: Option<PathBuf>,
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
        /// Normalise the speech level: a slow causal gain on the MFCC's c0
        /// (src/audio/level.rs). A model trained on it carries the setting
        /// in its bundle, so its sessions do the same.
        #[arg(long)]
        normalise_level: bool,
    },
    /// Describe a BVH file: joints, channels, frames, frame rate, duration.
    BvhInfo {
        /// The BVH file.
        file: PathBuf,
    },
    /// Describe a model bundle as JSON: its name, frame rate, window,
    /// smoothing and the latency the server gives its poses (frames and
    /// milliseconds), as `GET /v1/model` reports them.
    BundleInfo {
        /// The model bundle folder. Default: the default model.
        #[arg(long, env = "RECELL_BUNDLE")]
        bundle: Option<PathBuf>,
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
        /// Retarget the poses onto this rig: a BVH file (its hierarchy and
        /// rest pose; its motion is ignored), a glTF/GLB file (its first
        /// skin) or a JSON skeleton file.
        #[arg(long)]
        target: Option<PathBuf>,
        /// The joint map for --target: a JSON object of model joint name to
        /// target joint name. Default: found from the joint names.
        #[arg(long, requires = "target")]
        map: Option<PathBuf>,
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
        /// The server model to use (GET /v1/model lists them). Default: the
        /// server's default model.
        #[arg(long)]
        model: Option<String>,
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
        /// How the server sends poses: json or binary.
        #[arg(long, value_enum, default_value = "json")]
        pose_format: crate::server::protocol::PoseFormat,
        /// Have every session's poses retargeted onto this server target.
        #[arg(long)]
        target: Option<String>,
        /// The server model every session uses. Default: the server's default.
        #[arg(long)]
        model: Option<String>,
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
        /// Also time retargeting the speech's poses onto this rig (a BVH,
        /// glTF/GLB or JSON skeleton file); repeatable.
        #[arg(long)]
        target: Vec<PathBuf>,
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
            bundle,
            output,
        } => {
            let settings = match &bundle {
                Some(dir) => FeatureSettings::Bundle(dir),
                None => FeatureSettings::Dataset {
                    vocab: vocab.as_deref(),
                },
            };
            features(&audio, words.as_deref(), settings, &output)
        }
        Command::Dataset {
            genea_dir,
            output,
            quiet,
            normalise_level,
        } => {
            let mfcc = MfccConfig {
                level: normalise_level.then(LevelConfig::default),
                ..Default::default()
            };
            convert_dataset(&genea_dir, &output, mfcc, quiet)
        }
        Command::BvhInfo { file } => bvh_info(&file),
        Command::BundleInfo { bundle } => bundle_info(bundle.as_deref()),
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
            model,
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
                model,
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
            pose_format,
            target,
            model,
        } => {
            let mut plan = load_plan(url, sessions, duration, &wav, words.as_deref(), api_key)?;
            plan.pose_format = pose_format;
            plan.target = target;
            plan.model = model;
            load(plan, ramp, json.as_deref())
        }
        Command::Bench {
            bundle,
            speech,
            batches,
            seconds,
            target,
        } => bench(bundle.as_deref(), &speech, &batches, seconds, &target),
        Command::Generate {
            audio,
            words,
            bundle,
            format,
            rotation,
            target,
            map,
            output,
        } => {
            let format = format.unwrap_or(OutputFormat::for_path(&output));
            let input = GenerateInput {
                audio: &audio,
                words: words.as_deref(),
                bundle: bundle.as_deref(),
                target: target.as_deref(),
                map: map.as_deref(),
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
