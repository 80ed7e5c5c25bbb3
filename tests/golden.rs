//! The Rust streaming core against the PyTorch reference inference: golden
//! files written by `python -m recell_train.infer --golden` with each shipped
//! bundle (tests/data/golden/<bundle>/<case>/{features,latents,poses}.npy),
//! whose windows and smoothing differ.
//!
//! Two comparisons, because the model is auto-regressive:
//! - on PyTorch's own inputs (its features, and its previous latent at each
//!   step), tract's graphs and the Rust decoding give PyTorch's latents and
//!   poses: the same functions;
//! - running freely over the whole clip (each side feeding back its own
//!   latents), where rounding differences are amplified by the model: every
//!   pose channel still within 1e-4. (PyTorch in float32 is itself 6.2e-5
//!   from PyTorch in float64 on mary; see `tanh_from_exp` in the exporter for
//!   the tract kernel that once put this at 1e-3.)

use std::path::Path;
use std::sync::{Arc, OnceLock};

use recell::array::Matrix;
use recell::audio::read_wav;
use recell::features::SpeechFeatures;
use recell::model::Model;
use recell::model::decode::{OverlapAverage, SmoothingStream};
use recell::stream::{RotationFormat, generate};
use recell::text::read_transcript;

/// Any pose channel (root position in cm, rotation vectors in radians), and
/// any latent.
const SAME_INPUTS_TOLERANCE: f32 = 1e-5;
const FREE_RUNNING_TOLERANCE: f32 = 1e-4;

struct Case {
    name: &'static str,
    audio: &'static str,
    words: Option<&'static str>,
}

const MARY: Case = Case {
    name: "mary_with_words",
    audio: "tests/data/speech/mary.wav",
    words: Some("tests/data/speech/mary.TextGrid"),
};
const BOBBY: Case = Case {
    name: "bobby_audio_only",
    audio: "tests/data/speech/bobby.wav",
    words: None,
};

/// The shipped bundles, by their folder in models/.
const BUNDLES: [&str; 2] = ["default", "low-latency"];

fn model(bundle: &str) -> Arc<Model> {
    static MODELS: OnceLock<Vec<Arc<Model>>> = OnceLock::new();
    let models = MODELS.get_or_init(|| {
        let load = |name: &str| Model::load(&Path::new("models").join(name), &[1, 8]).unwrap();
        BUNDLES.iter().map(|name| Arc::new(load(name))).collect()
    });
    models[BUNDLES.iter().position(|b| *b == bundle).unwrap()].clone()
}

fn golden(bundle: &str, case: &Case, name: &str) -> Matrix {
    let dir = Path::new("tests/data/golden").join(bundle).join(case.name);
    Matrix::read_npy(&dir.join(format!("{name}.npy"))).unwrap()
}

fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Rust's features of the recording, with the transcript flag column, are
/// PyTorch's input exactly.
fn features_match(name: &str, case: &Case) {
    let model = model(name);
    let bundle = &model.bundle;
    let pcm = read_wav(Path::new(case.audio)).unwrap();
    let words = case.words.map(|w| read_transcript(Path::new(w)).unwrap());
    let features = SpeechFeatures::new(bundle.audio.clone(), bundle.vocabulary.clone())
        .unwrap()
        .compute(&pcm, words.as_deref().unwrap_or(&[]))
        .unwrap();
    let expected = golden(name, case, "features");
    assert_eq!(features.rows(), expected.rows());
    for row in 0..features.rows() {
        let flag = expected.row(row)[bundle.input.transcript_flag];
        assert_eq!(flag, if case.words.is_some() { 1.0 } else { 0.0 });
        assert_eq!(
            features.row(row),
            &expected.row(row)[..features.cols()],
            "row {row}"
        );
    }
}

fn same_inputs(bundle: &str, case: &Case) {
    let model = model(bundle);
    let b = &model.bundle;
    let features = golden(bundle, case, "features");
    let latents = golden(bundle, case, "latents");
    let mut inference = model.inference().unwrap();
    let frames = features.rows();
    let width = features.cols();
    let mut padded = vec![0.0; (b.past + frames + b.future) * width];
    padded[b.past * width..(b.past + frames) * width].copy_from_slice(features.as_slice());
    let mut encoded = Vec::new();
    inference
        .encode(&padded, b.past + frames + b.future, &mut encoded)
        .unwrap();
    let layout = b.encoding;
    let frame = |f: usize| &encoded[f * layout.size..(f + 1) * layout.size];
    let mut worst_latent = 0.0f32;
    for t in 0..latents.rows() {
        let past: Vec<f32> = (t..=t + b.past)
            .flat_map(|f| frame(f)[..layout.past].to_vec())
            .collect();
        let future: Vec<f32> = (t + b.past..=t + b.past + b.future)
            .rev()
            .flat_map(|f| frame(f)[layout.size - layout.future..].to_vec())
            .collect();
        let previous = if t == 0 {
            vec![0.0; b.latent_size]
        } else {
            latents.row(t - 1).to_vec()
        };
        let mut latent = Vec::new();
        inference
            .step(&past, &future, &previous, 1, &mut latent)
            .unwrap();
        worst_latent = worst_latent.max(largest_difference(&latent, latents.row(t)));
    }
    let mut decoded = Vec::new();
    inference
        .decode(latents.as_slice(), latents.rows(), &mut decoded)
        .unwrap();
    let poses = decode_poses(&model, &decoded, latents.rows());
    let expected = golden(bundle, case, "poses");
    let worst_pose = (0..expected.rows())
        .map(|f| largest_difference(&poses[f], expected.row(f)))
        .fold(0.0, f32::max);
    println!(
        "{bundle} {}: on PyTorch's inputs, latents within {worst_latent:.2e}, poses within {worst_pose:.2e}",
        case.name
    );
    assert!(worst_latent < SAME_INPUTS_TOLERANCE && worst_pose < SAME_INPUTS_TOLERANCE);
}

/// Overlap average, smoothing and de-normalisation of a whole clip's
/// decodings, through the same streaming parts a session uses.
fn decode_poses(model: &Model, decoded: &[f32], latents: usize) -> Vec<Vec<f32>> {
    let b = &model.bundle;
    let mut overlap = OverlapAverage::new(b.codec.kept());
    let mut smoothing = SmoothingStream::new(&b.smoothing);
    let mut smoothed = Vec::new();
    let per_latent = decoded.len() / latents;
    let mut units: Vec<Vec<f32>> = decoded
        .chunks_exact(per_latent)
        .map(|d| overlap.push(d))
        .collect();
    units.extend(overlap.finish());
    for unit in units {
        smoothed.extend(smoothing.push(unit));
    }
    smoothed.extend(smoothing.finish());
    smoothed
        .into_iter()
        .map(|unit| {
            let unit: Vec<f64> = unit.into_iter().map(f64::from).collect();
            let mut features = vec![0.0; b.codec.channels()];
            b.codec.decode(&unit, &mut features);
            features
        })
        .collect()
}

fn free_running(bundle: &str, case: &Case) {
    let pcm = read_wav(Path::new(case.audio)).unwrap();
    let words = case.words.map(|w| read_transcript(Path::new(w)).unwrap());
    let generation = generate(
        &model(bundle),
        &pcm,
        words.as_deref(),
        RotationFormat::Rotvec,
        None,
    )
    .unwrap();
    let expected = golden(bundle, case, "poses");
    assert_eq!(
        generation.poses.len(),
        expected.rows(),
        "{}: frames",
        case.name
    );
    let mut worst = (0.0f32, 0);
    for (pose, frame) in generation.poses.iter().zip(0..) {
        assert_eq!(pose.frame, frame as u64);
        let d = largest_difference(&pose.features, expected.row(frame));
        if d > worst.0 {
            worst = (d, frame);
        }
    }
    println!(
        "{bundle} {}: running freely, poses within {:.2e} (largest at frame {})",
        case.name, worst.0, worst.1
    );
    assert!(
        worst.0 < FREE_RUNNING_TOLERANCE,
        "{bundle} {}: {worst:?}",
        case.name
    );
}

/// Runs `check` for every bundle and case.
fn for_every_bundle_and_case(check: fn(&str, &Case)) {
    for bundle in BUNDLES {
        for case in [&MARY, &BOBBY] {
            check(bundle, case);
        }
    }
}

#[test]
fn features_are_pytorchs_input() {
    for_every_bundle_and_case(features_match);
}

#[test]
fn graphs_and_decoding_match_pytorch_on_its_own_inputs() {
    for_every_bundle_and_case(same_inputs);
}

#[test]
fn whole_clips_match_pytorch_running_freely() {
    for_every_bundle_and_case(free_running);
}
