//! The offline commands of `recell`: features, datasets, BVH files and
//! generation, all on local files with no server, plus `recell bench`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;

use super::OutputFormat;
use crate::array::Matrix;
use crate::audio::{MfccConfig, read_wav};
use crate::dataset::{self, Progress};
use crate::error::{FileError, create_file};
use crate::features::SpeechFeatures;
use crate::model::{Bundle, Model, default_bundle_dir};
use crate::motion::kinematics::joint_positions;
use crate::motion::pose::{frame_from_pose_features, pose_feature_count};
use crate::motion::retarget::Retargeter;
use crate::motion::{Motion, load_skeleton};
use crate::stream::{self, Pose, RotationFormat};
use crate::text::{Vocabulary, WordSpan, read_transcript};

pub(super) struct GenerateInput<'a> {
    pub(super) audio: &'a Path,
    pub(super) words: Option<&'a Path>,
    pub(super) bundle: Option<&'a Path>,
    pub(super) target: Option<&'a Path>,
    pub(super) map: Option<&'a Path>,
}

pub(super) fn generate_poses(
    input: &GenerateInput,
    format: OutputFormat,
    rotation: RotationFormat,
    output: &Path,
) -> anyhow::Result<()> {
    let model = Arc::new(Model::load(&bundle_or_default(input.bundle)?, &[1])?);
    let words = input.words.map(read_transcript).transpose()?;
    let target = input
        .target
        .map(|path| Retargeter::load(&model.bundle.skeleton, path, input.map))
        .transpose()?
        .map(Arc::new);
    let skeleton = target
        .as_ref()
        .map_or(&model.bundle.skeleton, |t| t.target())
        .clone();
    let pcm = read_wav(input.audio)?;
    let generation = stream::generate(&model, &pcm, words.as_deref(), rotation, target)
        .with_context(|| format!("generating poses for {}", input.audio.display()))?;
    for warning in &generation.warnings {
        eprintln!("warning ({}): {}", warning.code.name(), warning.message);
    }
    match format {
        OutputFormat::Bvh => {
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

pub(super) fn bench(
    bundle: Option<&Path>,
    speech: &Path,
    batches: &[usize],
    seconds: f64,
    targets: &[PathBuf],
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
    let mut report = crate::bench::table(model.bundle.fps, &rows);
    if !targets.is_empty() {
        let poses: Vec<Vec<f32>> =
            stream::generate(&model, &speech, None, RotationFormat::Rotvec, None)?
                .poses
                .into_iter()
                .map(|p| p.features)
                .collect();
        report.push('\n');
        for path in targets {
            let retargeter = Retargeter::load(&model.bundle.skeleton, path, None)?;
            let timing = crate::bench::retarget(&retargeter, &poses, budget);
            report.push_str(&format!(
                "retargeting onto {} ({} joints): {:.1} µs per frame (p50 {:.1}, p99 {:.1}), {:.2} % of a frame's 1/{} s\n",
                path.display(),
                retargeter.target().joints().len(),
                timing.mean.as_secs_f64() * 1e6,
                timing.p50.as_secs_f64() * 1e6,
                timing.p99.as_secs_f64() * 1e6,
                100.0 * timing.mean.as_secs_f64() * model.bundle.fps,
                model.bundle.fps
            ));
        }
    }
    print_stdout(&report)
}

/// The bundle folder named on the command line, or the default model's.
pub(super) fn bundle_or_default(bundle: Option<&Path>) -> anyhow::Result<PathBuf> {
    Ok(match bundle {
        Some(dir) => dir.to_path_buf(),
        None => default_bundle_dir()?,
    })
}

pub(super) fn write_jsonl(poses: &[Pose], output: &Path) -> Result<(), FileError> {
    use std::io::Write;
    let mut out = create_file(output)?;
    poses
        .iter()
        .try_for_each(|pose| writeln!(out, "{}", pose.to_json()))
        .and_then(|()| out.flush())
        .map_err(|e| FileError::io(output, e))
}

/// Where `recell features` takes its MFCC settings and vocabulary from.
pub(super) enum FeatureSettings<'a> {
    /// A bundle's own (`audio` in bundle.json and its vocabulary).
    Bundle(&'a Path),
    /// A new dataset's: the default MFCC, and this vocabulary or the default.
    Dataset { vocab: Option<&'a Path> },
}

impl FeatureSettings<'_> {
    fn load(&self) -> anyhow::Result<SpeechFeatures> {
        let (config, vocabulary) = match self {
            Self::Bundle(dir) => {
                let bundle = Bundle::load(dir)?;
                (bundle.audio, bundle.vocabulary)
            }
            Self::Dataset { vocab: Some(path) } => (MfccConfig::default(), Vocabulary::load(path)?),
            Self::Dataset { vocab: None } => (MfccConfig::default(), Vocabulary::default_english()),
        };
        Ok(SpeechFeatures::new(config, vocabulary)?)
    }
}

pub(super) fn features(
    audio: &Path,
    words: Option<&Path>,
    settings: FeatureSettings,
    output: &Path,
) -> anyhow::Result<()> {
    let features = settings.load()?;
    let vocabulary = features.vocabulary();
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

pub(super) fn convert_dataset(
    root: &Path,
    output: &Path,
    mfcc: MfccConfig,
    quiet: bool,
) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let mut warnings = 0;
    let manifest = dataset::convert(root, output, mfcc, &mut |event| match event {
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
    })?;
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

pub(super) fn bundle_info(bundle: Option<&Path>) -> anyhow::Result<()> {
    let bundle = Bundle::load(&bundle_or_default(bundle)?)?;
    let mut description = bundle.timing();
    description.insert("name".to_owned(), bundle.name.into());
    print_stdout(&format!("{:#}\n", serde_json::Value::Object(description)))
}

pub(super) fn bvh_info(file: &Path) -> anyhow::Result<()> {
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
pub(super) enum FrameSource {
    Channels(PathBuf),
    PoseFeatures(PathBuf),
}

pub(super) fn bvh_write(
    skeleton: &Path,
    source: &FrameSource,
    fps: f64,
    output: &Path,
) -> anyhow::Result<()> {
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

pub(super) fn positions(file: &Path, output: &Path) -> anyhow::Result<()> {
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
