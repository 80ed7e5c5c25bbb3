//! `recell dataset`: a GENEA-2022-layout folder (`trn/` and `val/`, each with
//! `wav/`, `tsv/` and `bvh/`) becomes frame-aligned arrays for training: per
//! clip a speech feature matrix and a pose feature matrix, and a manifest with
//! the skeleton, the pose channel names, the vocabulary (built on `trn/`) and
//! the clip lengths. Every clip is checked before any work is done, so a
//! missing file is reported at once, not an hour in.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::audio::{MfccConfig, read_wav};
use crate::error::{FileError, create_file};
use crate::features::SpeechFeatures;
use crate::motion::pose::{pose_feature_names, pose_features};
use crate::motion::{Motion, Skeleton};
use crate::text::{Vocabulary, WordSpan, read_transcript};

pub const SPLITS: [&str; 2] = ["trn", "val"];
pub const MANIFEST_FORMAT: &str = "recell.dataset.v1";
/// Audio and motion lengths of one clip may differ by this many frames before
/// the difference is reported as a warning (the longer one is cut either way).
pub const LENGTH_TOLERANCE_FRAMES: usize = 2;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error("{folder}: {problems}")]
    Layout { folder: String, problems: String },
    #[error("feature configuration: {0}")]
    Config(String),
}

/// One recording: its three files.
#[derive(Debug, Clone)]
pub struct Clip {
    pub split: &'static str,
    pub name: String,
    pub wav: PathBuf,
    pub tsv: PathBuf,
    pub bvh: PathBuf,
}

/// What a conversion reports as it goes.
pub enum Progress<'a> {
    Clip {
        done: usize,
        total: usize,
        clip: &'a ClipEntry,
    },
    Warning(String),
}

#[derive(Debug, Clone, Serialize)]
pub struct ClipEntry {
    pub split: &'static str,
    pub name: String,
    /// Frames in both arrays.
    pub frames: usize,
    pub audio_frames: usize,
    pub motion_frames: usize,
    pub audio_seconds: f64,
    pub speech: String,
    pub pose: String,
}

#[derive(Serialize)]
pub struct Manifest {
    pub format: &'static str,
    pub source: String,
    pub fps: f64,
    pub mfcc: MfccConfig,
    pub speech_columns: SpeechColumns,
    pub vocabulary: serde_json::Value,
    pub skeleton: serde_json::Value,
    pub pose_channels: Vec<String>,
    pub clips: Vec<ClipEntry>,
}

#[derive(Serialize)]
pub struct SpeechColumns {
    pub mfcc: usize,
    pub text: usize,
}

/// Finds every clip of the splits present, or says which files are missing.
pub fn find_clips(root: &Path) -> Result<Vec<Clip>, DatasetError> {
    if !root.is_dir() {
        return Err(FileError::invalid(root, "not a folder").into());
    }
    let mut clips = Vec::new();
    let mut problems = Vec::new();
    let present: Vec<&'static str> = SPLITS
        .into_iter()
        .filter(|s| root.join(s).is_dir())
        .collect();
    if !present.contains(&"trn") {
        problems
            .push("there is no trn/ folder (a GENEA 2022 folder holds trn/ and val/)".to_string());
    }
    for split in present {
        let folder = root.join(split);
        let listing = |kind: &str| -> Result<BTreeSet<String>, DatasetError> {
            let dir = folder.join(kind);
            if !dir.is_dir() {
                let message = "missing folder (each split holds wav/, tsv/ and bvh/)";
                return Err(FileError::invalid(&dir, message).into());
            }
            let mut stems = BTreeSet::new();
            for entry in std::fs::read_dir(&dir).map_err(|e| FileError::io(&dir, e))? {
                let path = entry.map_err(|e| FileError::io(&dir, e))?.path();
                let matches = path
                    .extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| e.eq_ignore_ascii_case(kind));
                if let (true, Some(stem)) = (matches, path.file_stem().and_then(|s| s.to_str())) {
                    stems.insert(stem.to_string());
                }
            }
            Ok(stems)
        };
        let (wavs, tsvs, bvhs) = (listing("wav")?, listing("tsv")?, listing("bvh")?);
        for name in wavs
            .union(&tsvs)
            .cloned()
            .collect::<BTreeSet<_>>()
            .union(&bvhs)
        {
            let missing: Vec<String> = [("wav", &wavs), ("tsv", &tsvs), ("bvh", &bvhs)]
                .iter()
                .filter(|(_, set)| !set.contains(name))
                .map(|(kind, _)| format!("{split}/{kind}/{name}.{kind}"))
                .collect();
            if missing.is_empty() {
                clips.push(Clip {
                    split,
                    name: name.clone(),
                    wav: folder.join("wav").join(format!("{name}.wav")),
                    tsv: folder.join("tsv").join(format!("{name}.tsv")),
                    bvh: folder.join("bvh").join(format!("{name}.bvh")),
                });
            } else {
                problems.push(format!(
                    "clip '{split}/{name}' is missing {}",
                    missing.join(" and ")
                ));
            }
        }
    }
    if clips.is_empty() && problems.is_empty() {
        problems.push("no clips found".into());
    }
    if !problems.is_empty() {
        return Err(DatasetError::Layout {
            folder: root.display().to_string(),
            problems: problems.join("; "),
        });
    }
    Ok(clips)
}

/// Converts the GENEA folder `root` into `out`, reporting progress.
pub fn convert(
    root: &Path,
    out: &Path,
    mfcc: MfccConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<Manifest, DatasetError> {
    let clips = find_clips(root)?;
    let transcripts: Vec<Vec<WordSpan>> = clips
        .iter()
        .map(|c| read_transcript(&c.tsv))
        .collect::<Result<_, _>>()?;
    let vocabulary = Vocabulary::build(
        clips
            .iter()
            .zip(&transcripts)
            .filter(|(clip, _)| clip.split == "trn")
            .flat_map(|(_, words)| words.iter().map(|w| w.word.as_str())),
    );
    let features =
        SpeechFeatures::new(mfcc, vocabulary).map_err(|e| DatasetError::Config(e.to_string()))?;
    for split in SPLITS {
        let dir = out.join(split);
        std::fs::create_dir_all(&dir).map_err(|e| FileError::io(&dir, e))?;
    }

    let mut skeleton: Option<Skeleton> = None;
    let mut entries = Vec::with_capacity(clips.len());
    for (index, (clip, words)) in clips.iter().zip(&transcripts).enumerate() {
        let entry = convert_clip(clip, words, &features, &mut skeleton, out, progress)?;
        progress(Progress::Clip {
            done: index + 1,
            total: clips.len(),
            clip: &entry,
        });
        entries.push(entry);
    }

    let skeleton = skeleton.expect("at least one clip");
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        source: root.display().to_string(),
        fps: features.mfcc_config().frames_per_second(),
        mfcc: features.mfcc_config().clone(),
        speech_columns: SpeechColumns {
            mfcc: features.mfcc_config().n_mfcc,
            text: features.vocabulary().one_hot_width(),
        },
        vocabulary: serde_json::from_str(&features.vocabulary().to_json())
            .expect("vocabulary JSON"),
        skeleton: skeleton.to_json(),
        pose_channels: pose_feature_names(&skeleton),
        clips: entries,
    };
    features.vocabulary().save(&out.join("vocab.json"))?;
    write_json(&out.join("manifest.json"), &manifest)?;
    Ok(manifest)
}

fn convert_clip(
    clip: &Clip,
    words: &[WordSpan],
    features: &SpeechFeatures,
    skeleton: &mut Option<Skeleton>,
    out: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<ClipEntry, DatasetError> {
    let unknown = features
        .vocabulary()
        .unknown_characters(words.iter().map(|w| w.word.as_str()));
    if !unknown.is_empty() {
        let listed: String = unknown.iter().collect();
        progress(Progress::Warning(format!(
            "{}/{}: characters outside the trn/ vocabulary, fed as UNK: {listed:?}",
            clip.split, clip.name
        )));
    }
    let pcm = read_wav(&clip.wav)?;
    let mut speech = features
        .compute(&pcm, words)
        .map_err(|e| FileError::invalid(&clip.tsv, e.to_string()))?;
    let motion = Motion::read(&clip.bvh)?;
    let fps = features.mfcc_config().frames_per_second();
    if (motion.fps() - fps).abs() > 1e-3 * fps {
        let message = format!(
            "motion is at {:.4} fps (Frame Time {}), features are at {fps} fps",
            motion.fps(),
            motion.frame_time
        );
        return Err(FileError::invalid(&clip.bvh, message).into());
    }
    match skeleton {
        None => *skeleton = Some(motion.skeleton.clone()),
        Some(first) if !first.same_hierarchy(&motion.skeleton) => {
            let message =
                "its hierarchy (joints, parents or channels) differs from the first clip's";
            return Err(FileError::invalid(&clip.bvh, message).into());
        }
        Some(_) => {}
    }
    let mut pose = pose_features(&motion);
    let (audio_frames, motion_frames) = (speech.rows(), pose.rows());
    let frames = audio_frames.min(motion_frames);
    if audio_frames.abs_diff(motion_frames) > LENGTH_TOLERANCE_FRAMES {
        progress(Progress::Warning(format!(
            "{}/{}: audio has {audio_frames} frames and motion {motion_frames}; both cut to {frames}",
            clip.split, clip.name
        )));
    }
    speech.truncate_rows(frames);
    pose.truncate_rows(frames);
    let speech_file = format!("{}/{}.speech.npy", clip.split, clip.name);
    let pose_file = format!("{}/{}.pose.npy", clip.split, clip.name);
    speech.write_npy(&out.join(&speech_file))?;
    pose.write_npy(&out.join(&pose_file))?;
    Ok(ClipEntry {
        split: clip.split,
        name: clip.name.clone(),
        frames,
        audio_frames,
        motion_frames,
        audio_seconds: pcm.duration_seconds(),
        speech: speech_file,
        pose: pose_file,
    })
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), FileError> {
    use std::io::Write;
    let mut file = create_file(path)?;
    serde_json::to_writer_pretty(&mut file, value)
        .map_err(std::io::Error::from)
        .and_then(|()| file.write_all(b"\n"))
        .and_then(|()| file.flush())
        .map_err(|e| FileError::io(path, e))
}
