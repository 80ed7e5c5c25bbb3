//! Every kind of bad input to the `recell` binary: malformed BVH, WAV and
//! transcript files, GENEA folders missing a file or holding a bad one,
//! unwritable outputs. Each must fail with a message that names the file and
//! the place, a non-zero exit and no panic.

mod cli_support;

use cli_support::{BOBBY_WAV, failure, genea_folder, path_str, standard_clips, write};

const SMALL_BVH: &str = "HIERARCHY\nROOT hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\tJOINT head\n\t{\n\t\tOFFSET 0 10 0\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 5 0\n\t\t}\n\t}\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333333\n0 90 0 1 2 3 4 5 6\n0 90 0 1 2 3 4 5 6\n";

#[test]
fn malformed_bvh_files_are_reported_with_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "brace.bvh",
            SMALL_BVH.replacen("\t}\n}\n", "\t}\n", 1),
            ":14: the hierarchy ends where '}' closing joint 'hips' (opened on line 3) was expected",
        ),
        (
            "channels.bvh",
            SMALL_BVH.replace("CHANNELS 3", "CHANNELS 4"),
            ":10: joint 'head' declares 4 channels but lists 3",
        ),
        (
            "short.bvh",
            SMALL_BVH.replacen("4 5 6\n", "4 5\n", 1),
            ":19: frame 0 has 8 values but the hierarchy has 9 channels",
        ),
        (
            "number.bvh",
            SMALL_BVH.replacen("0 90 0 1", "0 ninety 0 1", 1),
            ":19: frame 0, value 2: 'ninety' is not a number",
        ),
        (
            "truncated.bvh",
            SMALL_BVH[..SMALL_BVH.len() - 20].to_string(),
            "declares 2 frames but the file holds 1 (is it truncated?)",
        ),
        ("cut.bvh", SMALL_BVH[..60].to_string(), "no MOTION section"),
    ];
    for (name, text, expected) in cases {
        let path = write(dir.path(), name, text.as_bytes());
        let message = failure(&["bvh-info", path_str(&path)]);
        assert!(
            message.contains(name) && message.contains(expected),
            "{name}: {message}"
        );
    }
}

/// A WAV header for `format_tag` with no samples after it.
fn wav_header(format_tag: u16, bits: u16, data_bytes: u32) -> Vec<u8> {
    let mut bytes = Vec::new();
    bytes.extend_from_slice(b"RIFF");
    bytes.extend_from_slice(&(36 + data_bytes).to_le_bytes());
    bytes.extend_from_slice(b"WAVEfmt ");
    bytes.extend_from_slice(&16u32.to_le_bytes());
    bytes.extend_from_slice(&format_tag.to_le_bytes());
    bytes.extend_from_slice(&1u16.to_le_bytes());
    bytes.extend_from_slice(&16000u32.to_le_bytes());
    bytes.extend_from_slice(&(16000 * bits as u32 / 8).to_le_bytes());
    bytes.extend_from_slice(&(bits / 8).to_le_bytes());
    bytes.extend_from_slice(&bits.to_le_bytes());
    bytes.extend_from_slice(b"data");
    bytes.extend_from_slice(&data_bytes.to_le_bytes());
    bytes
}

#[test]
fn bad_wav_files_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.npy");
    let mut alaw = wav_header(6, 8, 4);
    alaw.extend_from_slice(&[1, 2, 3, 4]);
    let mut double = wav_header(3, 64, 8);
    double.extend_from_slice(&0.5f64.to_le_bytes());
    let cases = [
        ("alaw.wav", alaw, "cannot read this WAV file"),
        ("double.wav", double, "bits per sample is not 32"),
        (
            "empty.wav",
            wav_header(1, 16, 0),
            "the file holds no audio samples",
        ),
        (
            "garbage.wav",
            b"this is not audio at all".to_vec(),
            "cannot read this WAV file",
        ),
    ];
    for (name, bytes, expected) in cases {
        let path = write(dir.path(), name, &bytes);
        let message = failure(&["features", path_str(&path), "-o", path_str(&out)]);
        assert!(
            message.contains(name) && message.contains(expected),
            "{name}: {message}"
        );
    }
    assert!(!out.exists(), "no output is written for bad input");
}

#[test]
fn bad_transcripts_are_reported_with_line_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.npy");
    let cases = [
        (
            "words.tsv",
            "0.1\t0.4\tbobby\n0.4\tlater\tripped\n",
            "words.tsv:2: end time 'later' is not a number",
        ),
        (
            "reversed.tsv",
            "0.5\t0.2\tbobby\n",
            "reversed.tsv:1: end time 0.2 is before start time 0.5",
        ),
        ("words.txt", "0.1\t0.2\thi\n", "unknown transcript format"),
    ];
    for (name, text, expected) in cases {
        let path = write(dir.path(), name, text.as_bytes());
        let message = failure(&[
            "features",
            BOBBY_WAV,
            "--words",
            path_str(&path),
            "-o",
            path_str(&out),
        ]);
        assert!(message.contains(expected), "{name}: {message}");
    }
    let vocab = write(
        dir.path(),
        "vocab.json",
        b"{\"format\": \"recell.vocab.v1\",\n \"symbols\": [\"<pad>\"]}",
    );
    let message = failure(&[
        "features",
        BOBBY_WAV,
        "--vocab",
        path_str(&vocab),
        "-o",
        path_str(&out),
    ]);
    assert!(
        message.contains("vocab.json") && message.contains("must start with"),
        "{message}"
    );
}

#[test]
fn a_clip_missing_a_file_is_named_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let (genea, out) = (dir.path().join("genea"), dir.path().join("arrays"));
    genea_folder(&genea, &standard_clips());
    std::fs::remove_file(genea.join("val/tsv/val_mary.tsv")).unwrap();
    let message = failure(&["dataset", path_str(&genea), "-o", path_str(&out)]);
    assert!(
        message.contains("clip 'val/val_mary' is missing val/tsv/val_mary.tsv"),
        "{message}"
    );
    assert!(!out.exists(), "nothing is written when the layout is wrong");

    std::fs::remove_dir_all(genea.join("trn")).unwrap();
    let message = failure(&["dataset", path_str(&genea), "-o", path_str(&out)]);
    assert!(message.contains("there is no trn/ folder"), "{message}");
}

#[test]
fn a_bad_clip_inside_a_dataset_names_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let (genea, out) = (dir.path().join("genea"), dir.path().join("arrays"));
    genea_folder(&genea, &standard_clips());
    write(
        &genea.join("val/tsv"),
        "val_mary.tsv",
        b"0.1\t0.3\tmary\n0.3\t0.2\trolled\n",
    );
    let message = failure(&["dataset", path_str(&genea), "-o", path_str(&out)]);
    assert!(
        message.contains("val_mary.tsv:2: end time 0.2 is before start time 0.3"),
        "{message}"
    );
}

#[test]
fn unwritable_outputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = write(dir.path(), "a-file", b"");
    let inside_file = blocker.join("out.npy");
    let message = failure(&["features", BOBBY_WAV, "-o", path_str(&inside_file)]);
    assert!(message.contains(path_str(&inside_file)), "{message}");

    let genea = dir.path().join("genea");
    genea_folder(&genea, &standard_clips());
    let message = failure(&["dataset", path_str(&genea), "-o", path_str(&blocker)]);
    assert!(
        message.contains(path_str(&blocker.join("trn"))),
        "{message}"
    );
}
