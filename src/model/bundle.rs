//! The model bundle's description, `bundle.json` (written by
//! `python -m recell_train.export`, schema in training/bundle.schema.json),
//! read and checked for consistency before any graph is loaded: every size the
//! graphs and the stream depend on is derived here once, and a bundle whose
//! parts disagree is refused with a message naming the field.

use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::json;

use super::ModelError;
use crate::audio::{MfccConfig, MfccPlan};
use crate::error::read_text;
use crate::motion::pose::pose_feature_names;
use crate::motion::{PoseCodec, Skeleton};
use crate::text::Vocabulary;

pub const BUNDLE_FORMAT: &str = "recell.bundle";
pub const BUNDLE_FORMAT_VERSION: u64 = 1;

/// The graph inputs and outputs, by the names the exporter gives them.
pub mod names {
    pub const FRAME: &str = "frame";
    pub const ENCODING: &str = "encoding";
    pub const PAST: &str = "past";
    pub const FUTURE_REVERSED: &str = "future_reversed";
    pub const PREVIOUS: &str = "previous";
    pub const LATENT: &str = "latent";
    pub const POSES: &str = "poses";
}

/// A validated bundle description.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub name: String,
    pub fps: f64,
    pub audio: MfccConfig,
    pub vocabulary: Vocabulary,
    pub input: InputLayout,
    /// Frames of context before and after the window centre.
    pub past: usize,
    pub future: usize,
    pub latent_size: usize,
    pub encoding: EncodingLayout,
    pub poses_per_latent: usize,
    pub smoothing: Smoothing,
    pub skeleton: Skeleton,
    pub codec: PoseCodec,
    pub graphs: Graphs,
    /// `provenance` and `metrics` as the bundle has them, for reporting.
    pub provenance: serde_json::Value,
    pub metrics: serde_json::Value,
}

/// Where each part of the model's input row lies.
#[derive(Debug, Clone, PartialEq)]
pub struct InputLayout {
    pub width: usize,
    pub mfcc: Range<usize>,
    pub text: Range<usize>,
    /// The column that is 1 when the client supplies a transcript.
    pub transcript_flag: usize,
}

/// One encoded frame (the frame encoder's output) and the parts of it that
/// the step's windows take: the past window the first `past` values of each
/// frame, the future window the last `future` values. (A frame encoder that
/// also applies both GRUs' input weights gives [forward | backward]
/// projections; one that does not gives one encoding both windows take.)
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncodingLayout {
    pub size: usize,
    pub past: usize,
    pub future: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothing {
    pub window: usize,
    pub order: usize,
    /// Frames after the smoothed one that the filter reads: window / 2 for
    /// the centred filter, 0 for a causal one.
    pub lookahead: usize,
}

#[derive(Debug, Clone)]
pub struct Graphs {
    pub frame_encoder: GraphSpec,
    pub step: GraphSpec,
    pub decoder: GraphSpec,
}

/// One graph file and the names and shapes (batch axis first) of its tensors.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphSpec {
    pub file: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<Dim>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    Size(usize),
    Symbol(String),
}

#[derive(Deserialize)]
struct BundleJson {
    name: String,
    fps: f64,
    audio: MfccConfig,
    text: TextJson,
    input: InputJson,
    window: WindowJson,
    latent_size: usize,
    decoding: DecodingJson,
    smoothing: SmoothingJson,
    skeleton: serde_json::Value,
    pose: PoseJson,
    graphs: GraphsJson,
    provenance: serde_json::Value,
    metrics: serde_json::Value,
}

#[derive(Deserialize)]
struct TextJson {
    vocabulary: Vec<String>,
    file: String,
    lowercase: bool,
}

#[derive(Deserialize)]
struct InputJson {
    width: usize,
    mfcc_columns: [usize; 2],
    text_columns: [usize; 2],
    transcript_flag_column: usize,
}

#[derive(Deserialize)]
struct WindowJson {
    past: usize,
    future: usize,
}

#[derive(Deserialize)]
struct DecodingJson {
    poses_per_latent: usize,
    latent_t_covers_frames: Vec<usize>,
    overlap: String,
}

#[derive(Deserialize)]
struct SmoothingJson {
    method: String,
    window: usize,
    order: usize,
    edges: String,
    /// Absent in bundles from before it was a choice: the centred filter.
    lookahead: Option<usize>,
}

#[derive(Deserialize)]
struct PoseJson {
    channels: Vec<String>,
    kept_channels: Vec<usize>,
    constant_values: Vec<f64>,
    minimum: Vec<f64>,
    maximum: Vec<f64>,
}

#[derive(Deserialize)]
struct GraphsJson {
    frame_encoder: GraphSpec,
    step: GraphSpec,
    decoder: GraphSpec,
}

/// Poses each latent decodes to; the overlap averaging is written for three.
const POSES_PER_LATENT: usize = 3;

impl Bundle {
    /// Reads `dir/bundle.json` and checks every part against the others.
    pub fn load(dir: &Path) -> Result<Bundle, ModelError> {
        let path = dir.join("bundle.json");
        let text = read_text(&path).map_err(|e| ModelError::bundle(dir, e.to_string()))?;
        Self::parse(dir, &text)
    }

    /// Parses and validates the text of a bundle.json whose files lie in `dir`.
    pub fn parse(dir: &Path, text: &str) -> Result<Bundle, ModelError> {
        let fail = |message: String| ModelError::bundle(dir, message);
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| fail(format!("bundle.json line {}: {e}", e.line())))?;
        check_format(&value).map_err(fail)?;
        let json: BundleJson = serde_path_to_error::deserialize(value)
            .map_err(|e| fail(format!("bundle.json field {}: {}", e.path(), e.inner())))?;
        json.into_bundle(dir).map_err(fail)
    }

    /// Frames past t that step t needs before the end of the stream: its
    /// future window, and at least the frames its latent decodes beyond t
    /// (poses t..t + poses_per_latent - 1, which must lie in the recording:
    /// offline generation has a step for every frame but the last
    /// poses_per_latent - 1). Only a window of fewer future frames than that
    /// waits for the second.
    pub fn step_reach(&self) -> usize {
        self.future.max(self.poses_per_latent - 1)
    }

    /// Frames a pose waits for beyond its own: the step's reach, plus the
    /// frames the smoothing filter looks ahead.
    pub fn lookahead_frames(&self) -> usize {
        self.step_reach() + self.smoothing.lookahead
    }

    /// Frames between a frame's own audio and its pose: the pose of frame t
    /// can be computed once the audio up to the end of frame t +
    /// latency_frames is in (the lookahead, plus any reach of the MFCC
    /// window past the end of its frame).
    pub fn latency_frames(&self) -> usize {
        let mfcc_reach = (self.audio.n_fft / 2).saturating_sub(self.audio.hop_length);
        self.lookahead_frames() + mfcc_reach.div_ceil(self.audio.hop_length)
    }

    /// `latency_frames` in milliseconds.
    pub fn latency_ms(&self) -> f64 {
        1000.0 * self.latency_frames() as f64 / self.fps
    }

    /// How the poses are timed, for descriptions (`GET /v1/model`, `recell
    /// bundle-info`): frame rate, window, smoothing and the latency that
    /// follows from them.
    pub fn timing(&self) -> serde_json::Map<String, serde_json::Value> {
        let smoothing = &self.smoothing;
        let fields = [
            ("fps", json!(self.fps)),
            ("latency_frames", json!(self.latency_frames())),
            ("latency_ms", json!(self.latency_ms())),
            ("window", json!({"past": self.past, "future": self.future})),
            (
                "smoothing",
                json!({"window": smoothing.window, "order": smoothing.order,
                       "lookahead": smoothing.lookahead}),
            ),
        ];
        fields
            .map(|(key, value)| (key.to_owned(), value))
            .into_iter()
            .collect()
    }

    pub fn graph_path(&self, spec: &GraphSpec) -> PathBuf {
        self.dir.join(&spec.file)
    }
}

/// The format is checked before anything else, so that a bundle from a newer
/// exporter gets a message about its version, not about a field it renamed.
fn check_format(value: &serde_json::Value) -> Result<(), String> {
    let format = value.get("format").and_then(|f| f.as_str());
    if format != Some(BUNDLE_FORMAT) {
        return Err(format!(
            "bundle.json field format is {}, expected \"{BUNDLE_FORMAT}\"",
            value
                .get("format")
                .map_or("missing".into(), |f| f.to_string())
        ));
    }
    match value.get("format_version").and_then(|v| v.as_u64()) {
        Some(BUNDLE_FORMAT_VERSION) => Ok(()),
        Some(other) => Err(format!(
            "bundle.json field format_version is {other}: this recell reads version \
             {BUNDLE_FORMAT_VERSION} (export the bundle with a matching recell_train, or upgrade recell)"
        )),
        None => Err("bundle.json field format_version is missing or not an integer".into()),
    }
}

fn expect(field: &str, found: impl std::fmt::Debug, expected: impl std::fmt::Debug) -> String {
    format!("bundle.json field {field} is {found:?}, expected {expected:?}")
}

impl BundleJson {
    fn into_bundle(self, dir: &Path) -> Result<Bundle, String> {
        MfccPlan::new(self.audio.clone()).map_err(|e| format!("bundle.json field audio: {e}"))?;
        let frame_rate = self.audio.frames_per_second();
        if (self.fps - frame_rate).abs() > 1e-9 {
            return Err(format!(
                "bundle.json field fps is {}, but audio gives {frame_rate} frames a second \
                 (sample_rate / hop_length)",
                self.fps
            ));
        }
        let vocabulary = self.text_vocabulary(dir)?;
        let input = self.input_layout(&vocabulary)?;
        self.check_decoding()?;
        let smoothing = self.smoothing()?;
        let skeleton = Skeleton::from_json(&self.skeleton.to_string())
            .map_err(|e| format!("bundle.json field skeleton: {}", e.message))?;
        let codec = self.pose_codec(&skeleton)?;
        let encoding = self.check_graphs(dir, &input, codec.kept())?;
        Ok(Bundle {
            dir: dir.to_path_buf(),
            name: self.name,
            fps: self.fps,
            audio: self.audio,
            vocabulary,
            input,
            past: self.window.past,
            future: self.window.future,
            latent_size: self.latent_size,
            encoding,
            poses_per_latent: POSES_PER_LATENT,
            smoothing,
            skeleton,
            codec,
            graphs: Graphs {
                frame_encoder: self.graphs.frame_encoder,
                step: self.graphs.step,
                decoder: self.graphs.decoder,
            },
            provenance: self.provenance,
            metrics: self.metrics,
        })
    }

    /// The vocabulary of bundle.json, which must equal the vocabulary file
    /// beside it (the file `recell features --vocab` reads in training).
    fn text_vocabulary(&self, dir: &Path) -> Result<Vocabulary, String> {
        if !self.text.lowercase {
            return Err(expect("text.lowercase", false, true));
        }
        let vocabulary = Vocabulary::from_symbols(&self.text.vocabulary)
            .map_err(|e| format!("bundle.json field text.vocabulary: {e}"))?;
        let file = Vocabulary::load(&dir.join(&self.text.file)).map_err(|e| e.to_string())?;
        if file != vocabulary {
            return Err(format!(
                "{} and bundle.json field text.vocabulary hold different symbols",
                self.text.file
            ));
        }
        Ok(vocabulary)
    }

    fn input_layout(&self, vocabulary: &Vocabulary) -> Result<InputLayout, String> {
        let mfcc = 0..self.audio.n_mfcc;
        let text = mfcc.end..mfcc.end + vocabulary.one_hot_width();
        let input = &self.input;
        if input.mfcc_columns != [mfcc.start, mfcc.end] {
            return Err(expect(
                "input.mfcc_columns",
                input.mfcc_columns,
                [mfcc.start, mfcc.end],
            ));
        }
        if input.text_columns != [text.start, text.end] {
            return Err(expect(
                "input.text_columns",
                input.text_columns,
                [text.start, text.end],
            ));
        }
        if input.transcript_flag_column != text.end {
            return Err(expect(
                "input.transcript_flag_column",
                input.transcript_flag_column,
                text.end,
            ));
        }
        if input.width != text.end + 1 {
            return Err(expect("input.width", input.width, text.end + 1));
        }
        Ok(InputLayout {
            width: input.width,
            mfcc,
            text,
            transcript_flag: input.transcript_flag_column,
        })
    }

    fn check_decoding(&self) -> Result<(), String> {
        let decoding = &self.decoding;
        if decoding.poses_per_latent != POSES_PER_LATENT {
            return Err(expect(
                "decoding.poses_per_latent",
                decoding.poses_per_latent,
                POSES_PER_LATENT,
            ));
        }
        if decoding.latent_t_covers_frames != [0, 1, 2] {
            return Err(expect(
                "decoding.latent_t_covers_frames",
                &decoding.latent_t_covers_frames,
                [0, 1, 2],
            ));
        }
        if decoding.overlap != "mean" {
            return Err(expect("decoding.overlap", &decoding.overlap, "mean"));
        }
        Ok(())
    }

    fn smoothing(&self) -> Result<Smoothing, String> {
        let s = &self.smoothing;
        if s.method != "savitzky_golay" {
            return Err(expect("smoothing.method", &s.method, "savitzky_golay"));
        }
        if s.edges != "nearest" {
            return Err(expect("smoothing.edges", &s.edges, "nearest"));
        }
        if s.window.is_multiple_of(2) || s.order >= s.window {
            return Err(format!(
                "bundle.json field smoothing: window {} must be odd and greater than order {}",
                s.window, s.order
            ));
        }
        let lookahead = s.lookahead.unwrap_or(s.window / 2);
        if lookahead >= s.window {
            return Err(format!(
                "bundle.json field smoothing.lookahead: {lookahead} frames, but the window has only {}",
                s.window
            ));
        }
        Ok(Smoothing {
            window: s.window,
            order: s.order,
            lookahead,
        })
    }

    fn pose_codec(&self, skeleton: &Skeleton) -> Result<PoseCodec, String> {
        let expected = pose_feature_names(skeleton);
        if self.pose.channels != expected {
            let first_difference = (0..expected.len().max(self.pose.channels.len()))
                .find(|&i| self.pose.channels.get(i) != expected.get(i))
                .unwrap_or(0);
            return Err(format!(
                "bundle.json field pose.channels has {} names, the skeleton gives {}; they first \
                 differ at index {first_difference} ({:?} vs {:?})",
                self.pose.channels.len(),
                expected.len(),
                self.pose.channels.get(first_difference),
                expected.get(first_difference),
            ));
        }
        if self.pose.constant_values.len() != expected.len() {
            return Err(expect(
                "pose.constant_values length",
                self.pose.constant_values.len(),
                expected.len(),
            ));
        }
        PoseCodec::new(
            self.pose.kept_channels.clone(),
            self.pose.constant_values.clone(),
            self.pose.minimum.clone(),
            self.pose.maximum.clone(),
        )
        .map_err(|e| format!("bundle.json field pose: {e}"))
    }

    /// Checks the declared tensors against the sizes the rest of the bundle
    /// implies; returns the encoding width and the widths of it that the
    /// past and future windows take. (The graph files themselves are checked
    /// against these declarations when they load.)
    fn check_graphs(
        &self,
        dir: &Path,
        input: &InputLayout,
        kept: usize,
    ) -> Result<EncodingLayout, String> {
        let graphs = &self.graphs;
        let last_dim = |field: &str, spec: &GraphSpec, outputs: bool, index: usize| {
            let tensors = if outputs { &spec.outputs } else { &spec.inputs };
            match tensors.get(index).and_then(|t| t.shape.last()) {
                Some(Dim::Size(width)) => Ok(*width),
                _ => Err(format!("bundle.json field {field} must end in a size")),
            }
        };
        let layout = EncodingLayout {
            size: last_dim(
                "graphs.frame_encoder.outputs[0].shape",
                &graphs.frame_encoder,
                true,
                0,
            )?,
            past: last_dim("graphs.step.inputs[0].shape", &graphs.step, false, 0)?,
            future: last_dim("graphs.step.inputs[1].shape", &graphs.step, false, 1)?,
        };
        if layout.past > layout.size || layout.future > layout.size {
            return Err(format!(
                "bundle.json field graphs.step: the windows take {} and {} values of each \
                 frame, but the frame encoder gives only {}",
                layout.past, layout.future, layout.size
            ));
        }
        let (encoding, past_width, future_width) = (layout.size, layout.past, layout.future);
        let (latent, past, future) = (
            self.latent_size,
            self.window.past + 1,
            self.window.future + 1,
        );
        let checks: [(&str, &GraphSpec, Tensors, Tensors); 3] = [
            (
                "frame_encoder",
                &graphs.frame_encoder,
                vec![(names::FRAME, vec![input.width])],
                vec![(names::ENCODING, vec![encoding])],
            ),
            (
                "step",
                &graphs.step,
                vec![
                    (names::PAST, vec![past, past_width]),
                    (names::FUTURE_REVERSED, vec![future, future_width]),
                    (names::PREVIOUS, vec![latent]),
                ],
                vec![(names::LATENT, vec![latent])],
            ),
            (
                "decoder",
                &graphs.decoder,
                vec![(names::LATENT, vec![latent])],
                vec![(names::POSES, vec![POSES_PER_LATENT, kept])],
            ),
        ];
        for (graph, spec, inputs, outputs) in checks {
            check_tensors(&format!("graphs.{graph}.inputs"), &spec.inputs, &inputs)?;
            check_tensors(&format!("graphs.{graph}.outputs"), &spec.outputs, &outputs)?;
            let file = dir.join(&spec.file);
            if !file.is_file() {
                return Err(format!(
                    "graphs.{graph}.file names {}, which does not exist",
                    file.display()
                ));
            }
        }
        Ok(layout)
    }
}

/// Expected tensors: names and shapes without the batch axis.
type Tensors = Vec<(&'static str, Vec<usize>)>;

/// Each declared tensor must have the expected name and the shape
/// `["batch", ...expected]`.
fn check_tensors(
    field: &str,
    declared: &[TensorSpec],
    expected: &[(&'static str, Vec<usize>)],
) -> Result<(), String> {
    let names: Vec<&str> = declared.iter().map(|t| t.name.as_str()).collect();
    let expected_names: Vec<&str> = expected.iter().map(|(n, _)| *n).collect();
    if names != expected_names {
        return Err(format!(
            "bundle.json field {field}: names {names:?}, expected {expected_names:?}"
        ));
    }
    for (index, (tensor, (_, dims))) in declared.iter().zip(expected).enumerate() {
        let wanted: Vec<Dim> = std::iter::once(Dim::Symbol("batch".into()))
            .chain(dims.iter().map(|&d| Dim::Size(d)))
            .collect();
        if tensor.shape != wanted {
            return Err(format!(
                "bundle.json field {field}[{index}].shape ({}) is {}, expected {}",
                tensor.name,
                show_shape(&tensor.shape),
                show_shape(&wanted)
            ));
        }
    }
    Ok(())
}

fn show_shape(shape: &[Dim]) -> String {
    let dims: Vec<String> = shape
        .iter()
        .map(|d| match d {
            Dim::Size(n) => n.to_string(),
            Dim::Symbol(s) => format!("\"{s}\""),
        })
        .collect();
    format!("[{}]", dims.join(", "))
}
