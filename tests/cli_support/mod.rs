//! Test side of the command-line tests: running the `recell` binary and
//! reading its failures, the shipped recordings, GENEA-layout folders built
//! from them with motion on the GENEA 2022 skeleton, and edited copies of the
//! default bundle.

// Each test crate that includes this module uses a part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use recell::motion::Motion;
use recell::text::read_transcript;

pub const BOBBY_WAV: &str = "tests/data/speech/bobby.wav";
pub const BOBBY_WORDS: &str = "tests/data/speech/bobby_words.TextGrid";
pub const MARY_WAV: &str = "tests/data/speech/mary.wav";
pub const MARY_WORDS: &str = "tests/data/speech/mary.TextGrid";
pub const GENEA_REST: &str = "../shared/reference/genea2022-rest.bvh";

pub fn recell(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_recell"))
        .args(args)
        .output()
        .expect("the recell binary runs")
}

pub fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Runs recell expecting failure; returns its message.
pub fn failure(args: &[&str]) -> String {
    let output = recell(args);
    let message = stderr(&output);
    assert!(!output.status.success(), "expected failure for {args:?}");
    assert!(
        !message.contains("panicked"),
        "panic for {args:?}: {message}"
    );
    assert!(message.starts_with("error: "), "{message}");
    message
}

pub fn path_str(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// A GENEA transcript of a TextGrid's words.
pub fn tsv_of(textgrid: &str) -> String {
    read_transcript(Path::new(textgrid))
        .unwrap()
        .iter()
        .map(|w| format!("{}\t{}\t{}\n", w.start, w.end, w.word))
        .collect()
}

/// Motion on the GENEA skeleton: the rest pose with every rotation swaying.
pub fn genea_motion(frames: usize) -> Motion {
    let rest = Motion::read(Path::new(GENEA_REST)).unwrap();
    let width = rest.skeleton.channel_count();
    let mut values = Vec::with_capacity(frames * width);
    for frame in 0..frames {
        for (column, &value) in rest.frame(0).iter().enumerate() {
            let is_rotation = column % 6 >= 3;
            let sway = (frame as f64 * 0.2 + column as f64).sin() * 10.0;
            values.push(if is_rotation { value + sway } else { value });
        }
    }
    Motion::new(rest.skeleton, rest.frame_time, values)
}

pub struct Clip<'a> {
    pub split: &'a str,
    pub name: &'a str,
    pub wav: &'a str,
    pub words: &'a str,
    pub motion_frames: usize,
}

pub fn genea_folder(root: &Path, clips: &[Clip]) {
    for clip in clips {
        let split = root.join(clip.split);
        for kind in ["wav", "tsv", "bvh"] {
            std::fs::create_dir_all(split.join(kind)).unwrap();
        }
        std::fs::copy(
            clip.wav,
            split.join("wav").join(format!("{}.wav", clip.name)),
        )
        .unwrap();
        std::fs::write(
            split.join("tsv").join(format!("{}.tsv", clip.name)),
            tsv_of(clip.words),
        )
        .unwrap();
        genea_motion(clip.motion_frames)
            .write(&split.join("bvh").join(format!("{}.bvh", clip.name)))
            .unwrap();
    }
}

pub fn standard_clips() -> [Clip<'static>; 2] {
    [
        Clip {
            split: "trn",
            name: "trn_bobby",
            wav: BOBBY_WAV,
            words: BOBBY_WORDS,
            motion_frames: 36,
        },
        Clip {
            split: "val",
            name: "val_mary",
            wav: MARY_WAV,
            words: MARY_WORDS,
            motion_frames: 50,
        },
    ]
}

pub fn write(dir: &Path, name: &str, contents: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path
}

/// A copy of models/default (graphs and descriptions, not the PyTorch
/// weights or pictures) with `edit` applied to its bundle.json.
pub fn edited_default_bundle(
    edit: impl FnOnce(&mut serde_json::Value, &Path),
) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir("models/default").unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name();
        if name != "weights.pt" && !name.to_string_lossy().ends_with(".png") {
            std::fs::copy(entry.path(), dir.path().join(name)).unwrap();
        }
    }
    let path = dir.path().join("bundle.json");
    let mut bundle: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut bundle, dir.path());
    std::fs::write(&path, serde_json::to_string(&bundle).unwrap()).unwrap();
    dir
}
