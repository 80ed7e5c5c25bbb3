//! The `recell` binary on real files: the shipped speech recordings, the GENEA
//! 2022 skeleton and GENEA-layout folders built here from them, each command's
//! output checked against the library. Bad files of every kind:
//! cli_errors.rs.

mod cli_support;

use std::path::Path;

use cli_support::{
    BOBBY_WAV, BOBBY_WORDS, GENEA_REST, MARY_WAV, MARY_WORDS, edited_default_bundle, failure,
    genea_folder, genea_motion, path_str, recell, standard_clips, stderr, tsv_of, write,
};
use recell::array::Matrix;
use recell::motion::Motion;

#[test]
fn features_of_real_speech_with_a_textgrid() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bobby.npy");
    let output = recell(&[
        "features",
        BOBBY_WAV,
        "--words",
        BOBBY_WORDS,
        "-o",
        path_str(&out),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let m = Matrix::read_npy(&out).unwrap();
    // 57342 samples at 48 kHz: 35 whole thirtieths of a second.
    assert_eq!((m.rows(), m.cols()), (35, 66));
    let text_frames = (0..m.rows())
        .filter(|&r| m.row(r)[26..].contains(&1.0))
        .count();
    // The words cover 0.065 s to 1.117 s: frames 1 to 32.
    assert_eq!(text_frames, 32);
    assert!(stderr(&output).contains("35 frames x 66 features"));
}

#[test]
fn features_with_a_tsv_equal_features_with_the_same_words_as_textgrid() {
    let dir = tempfile::tempdir().unwrap();
    let tsv = dir.path().join("mary.tsv");
    std::fs::write(&tsv, tsv_of(MARY_WORDS)).unwrap();
    let (a, b) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    assert!(
        recell(&[
            "features",
            MARY_WAV,
            "--words",
            path_str(&tsv),
            "-o",
            path_str(&a)
        ])
        .status
        .success()
    );
    assert!(
        recell(&[
            "features",
            MARY_WAV,
            "--words",
            MARY_WORDS,
            "-o",
            path_str(&b)
        ])
        .status
        .success()
    );
    assert_eq!(Matrix::read_npy(&a).unwrap(), Matrix::read_npy(&b).unwrap());
}

#[test]
fn features_without_words_have_empty_text_columns() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mary.npy");
    assert!(
        recell(&["features", MARY_WAV, "-o", path_str(&out)])
            .status
            .success()
    );
    let m = Matrix::read_npy(&out).unwrap();
    assert_eq!(m.rows(), 89745 * 30 / 48000);
    assert!((0..m.rows()).all(|r| m.row(r)[26..].iter().all(|&x| x == 0.0)));
    assert!((0..m.rows()).any(|r| m.row(r)[1] != 0.0));
}

#[test]
fn dataset_converts_a_genea_folder() {
    let dir = tempfile::tempdir().unwrap();
    let (genea, out) = (dir.path().join("genea"), dir.path().join("arrays"));
    genea_folder(&genea, &standard_clips());
    let output = recell(&["dataset", path_str(&genea), "-o", path_str(&out)]);
    let log = stderr(&output);
    assert!(output.status.success(), "{log}");
    assert!(
        log.contains("[1/2] trn/trn_bobby: 1.2 s, 35 frames"),
        "{log}"
    );
    // mary: 56 audio frames against 50 motion frames is reported.
    assert!(
        log.contains("warning: val/val_mary: audio has 56 frames and motion 50; both cut to 50"),
        "{log}"
    );

    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["format"], "recell.dataset.v1");
    assert_eq!(manifest["skeleton"]["joints"].as_array().unwrap().len(), 83);
    let channels = manifest["pose_channels"].as_array().unwrap();
    assert_eq!(channels.len(), 3 + 83 * 3);
    // The vocabulary is built on trn/ only: "bobby ripped the ledger".
    let symbols: Vec<&str> = manifest["vocabulary"]["symbols"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    assert_eq!(
        symbols,
        [
            "<pad>", "<unk>", "b", "d", "e", "g", "h", "i", "l", "o", "p", "r", "t", "y"
        ]
    );
    assert_eq!(manifest["speech_columns"]["text"], 13);

    let clips = manifest["clips"].as_array().unwrap();
    for (clip, frames) in clips.iter().zip([35, 50]) {
        assert_eq!(clip["frames"], frames);
        let speech = Matrix::read_npy(&out.join(clip["speech"].as_str().unwrap())).unwrap();
        let pose = Matrix::read_npy(&out.join(clip["pose"].as_str().unwrap())).unwrap();
        assert_eq!((speech.rows(), speech.cols()), (frames, 26 + 13));
        assert_eq!((pose.rows(), pose.cols()), (frames, channels.len()));
        // The root position columns hold body_world's position channels (zero here)...
        assert!(pose.column(0).all(|x| x == 0.0));
        // ...and the pelvis rotation follows the BVH, frame by frame.
        let motion = genea_motion(frames);
        let pelvis = motion.skeleton.joint_index("b_root").unwrap();
        for frame in [0, frames - 1] {
            let rotation =
                motion.skeleton.joints()[pelvis].local_rotation(&motion.frame(frame)[6..12]);
            let rotvec = recell::motion::rotation::matrix_to_rotvec(&rotation);
            let column = 3 + 3 * pelvis;
            for axis in 0..3 {
                assert!((pose.row(frame)[column + axis] as f64 - rotvec[axis]).abs() < 1e-5);
            }
        }
    }
    assert!(Matrix::read_npy(&out.join("val/val_mary.speech.npy")).is_ok());
    assert!(out.join("vocab.json").is_file());
}

#[test]
fn dataset_normalises_the_level_when_asked_and_says_so_in_its_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let genea = dir.path().join("genea");
    genea_folder(&genea, &standard_clips());
    let (plain, levelled) = (dir.path().join("plain"), dir.path().join("levelled"));
    for (out, flags) in [(&plain, &[][..]), (&levelled, &["--normalise-level"][..])] {
        let args = [
            &["dataset", path_str(&genea), "-o", path_str(out), "--quiet"][..],
            flags,
        ]
        .concat();
        let output = recell(&args);
        assert!(output.status.success(), "{}", stderr(&output));
    }
    let level_of = |out: &Path| {
        let manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap())
                .unwrap();
        manifest["mfcc"].get("level").cloned()
    };
    assert_eq!(level_of(&plain), None);
    assert_eq!(
        level_of(&levelled),
        Some(serde_json::to_value(recell::audio::LevelConfig::default()).unwrap())
    );
    let [a, b] = [&plain, &levelled]
        .map(|out| Matrix::read_npy(&out.join("val/val_mary.speech.npy")).unwrap());
    assert!((0..a.rows()).all(|r| a.row(r)[1..] == b.row(r)[1..]));
    assert!((0..a.rows()).any(|r| a.row(r)[0] != b.row(r)[0]));
}

#[test]
fn dataset_vocabulary_feeds_features() {
    let dir = tempfile::tempdir().unwrap();
    let (genea, out) = (dir.path().join("genea"), dir.path().join("arrays"));
    genea_folder(&genea, &standard_clips());
    assert!(
        recell(&["dataset", path_str(&genea), "-o", path_str(&out), "--quiet"])
            .status
            .success()
    );
    let features = dir.path().join("f.npy");
    let vocab = out.join("vocab.json");
    let output = recell(&[
        "features",
        BOBBY_WAV,
        "--words",
        BOBBY_WORDS,
        "--vocab",
        path_str(&vocab),
        "-o",
        path_str(&features),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    // Same vocabulary, same recording: the arrays agree with the dataset's.
    assert_eq!(
        Matrix::read_npy(&features).unwrap(),
        Matrix::read_npy(&out.join("trn/trn_bobby.speech.npy")).unwrap()
    );
}

#[test]
fn features_follow_a_bundles_audio_settings() {
    let dir = tempfile::tempdir().unwrap();
    // The default bundle, made to normalise the level.
    let levelled = edited_default_bundle(|b, _| {
        b["audio"]["level"] = serde_json::to_value(recell::audio::LevelConfig::default()).unwrap()
    });
    let bundle = levelled.path();
    let (of_bundle, of_dataset) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    let vocab = bundle.join("vocab.json");
    for args in [
        ["--bundle", path_str(bundle), "-o", path_str(&of_bundle)],
        ["--vocab", path_str(&vocab), "-o", path_str(&of_dataset)],
    ] {
        let output = recell(&[&["features", MARY_WAV, "--words", MARY_WORDS][..], &args].concat());
        assert!(output.status.success(), "{}", stderr(&output));
    }
    // The bundle's settings normalise the level (c0), the dataset's default does not.
    let (a, b) = (
        Matrix::read_npy(&of_bundle).unwrap(),
        Matrix::read_npy(&of_dataset).unwrap(),
    );
    assert_eq!(a.rows(), b.rows());
    assert!((0..a.rows()).all(|r| a.row(r)[1..] == b.row(r)[1..]));
    assert!((0..a.rows()).any(|r| a.row(r)[0] != b.row(r)[0]));
}

#[test]
fn bvh_info_describes_the_genea_skeleton() {
    let output = recell(&["bvh-info", GENEA_REST]);
    let text = String::from_utf8(output.stdout).unwrap();
    assert!(output.status.success());
    for expected in [
        "joints: 83",
        "channels: 498",
        "frames: 1",
        "(30.000 fps)",
        "duration: 0.033 s",
        "      b_spine0: Xposition",
    ] {
        assert!(text.contains(expected), "missing {expected:?} in\n{text}");
    }
}

#[test]
fn bvh_write_and_positions_round_trip_through_files() {
    let dir = tempfile::tempdir().unwrap();
    let skeleton = "../shared/reference/genea2022-skeleton.json";
    let motion = genea_motion(5);
    let rows: Vec<f32> = (0..5)
        .flat_map(|f| motion.frame(f).iter().map(|&v| v as f32))
        .collect();
    let channels = dir.path().join("channels.npy");
    Matrix::from_vec(5, 498, rows).write_npy(&channels).unwrap();
    let bvh = dir.path().join("out.bvh");
    let output = recell(&[
        "bvh-write",
        "--skeleton",
        skeleton,
        "--channels",
        path_str(&channels),
        "-o",
        path_str(&bvh),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let written = Motion::read(&bvh).unwrap();
    assert_eq!(written.frame_count(), 5);
    assert!((written.fps() - 30.0).abs() < 1e-9);
    for f in 0..5 {
        for (a, b) in written.frame(f).iter().zip(motion.frame(f)) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    let positions = dir.path().join("positions.npy");
    let output = recell(&["positions", path_str(&bvh), "-o", path_str(&positions)]);
    assert!(output.status.success(), "{}", stderr(&output));
    let p = Matrix::read_npy(&positions).unwrap();
    assert_eq!((p.rows(), p.cols()), (5, 83 * 3));
    let expected = recell::motion::kinematics::joint_positions(&written.skeleton, written.frame(4));
    for (joint, position) in expected.iter().enumerate() {
        for axis in 0..3 {
            assert!((p.row(4)[3 * joint + axis] as f64 - position[axis]).abs() < 1e-3);
        }
    }
    // The pelvis sits 93.2 cm from the world root, however that is turned.
    let pelvis = &p.row(0)[3..6];
    assert!((pelvis.iter().map(|x| x * x).sum::<f32>().sqrt() - 93.2).abs() < 1e-4);

    // The same motion as pose features (what `recell dataset` writes) gives the same joints.
    let genea = dir.path().join("genea");
    genea_folder(&genea, &standard_clips()[..1]);
    let arrays = dir.path().join("arrays");
    assert!(
        recell(&[
            "dataset",
            path_str(&genea),
            "-o",
            path_str(&arrays),
            "--quiet"
        ])
        .status
        .success()
    );
    let from_features = dir.path().join("from_features.bvh");
    let pose = arrays.join("trn/trn_bobby.pose.npy");
    let output = recell(&[
        "bvh-write",
        "--skeleton",
        skeleton,
        "--pose-features",
        path_str(&pose),
        "-o",
        path_str(&from_features),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let rebuilt = Motion::read(&from_features).unwrap();
    let original = genea_motion(36);
    for frame in [0, 20, 34] {
        let a =
            recell::motion::kinematics::joint_positions(&rebuilt.skeleton, rebuilt.frame(frame));
        let b =
            recell::motion::kinematics::joint_positions(&original.skeleton, original.frame(frame));
        for (p, q) in a.iter().zip(&b) {
            assert!((*p - *q).length() < 1e-2, "frame {frame}: {p} vs {q}");
        }
    }
    let message = failure(&["bvh-write", "--skeleton", skeleton, "-o", path_str(&bvh)]);
    assert!(
        message.contains("--channels") && message.contains("--pose-features"),
        "{message}"
    );

    let wrong = dir.path().join("wrong.npy");
    Matrix::zeros(2, 497).write_npy(&wrong).unwrap();
    let message = failure(&[
        "bvh-write",
        "--skeleton",
        skeleton,
        "--channels",
        path_str(&wrong),
        "-o",
        path_str(&bvh),
    ]);
    assert!(
        message.contains("wrong.npy: has 497 columns but the skeleton has 498 channels"),
        "{message}"
    );
}

#[test]
fn help_explains_every_flag() {
    let text = String::from_utf8(recell(&["features", "--help"]).stdout).unwrap();
    for flag in [
        "--words",
        "--vocab",
        "--bundle",
        "--output",
        "TextGrid",
        "RECELL_VOCAB",
    ] {
        assert!(text.contains(flag), "{flag} missing from\n{text}");
    }
    let text = String::from_utf8(recell(&["dataset", "--help"]).stdout).unwrap();
    assert!(
        text.contains("--quiet") && text.contains("manifest.json"),
        "{text}"
    );
}

#[test]
fn generate_writes_a_bvh_and_json_lines_of_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let bvh = dir.path().join("mary.bvh");
    let jsonl = dir.path().join("mary.jsonl");
    for out in [&bvh, &jsonl] {
        let output = recell(&[
            "generate",
            MARY_WAV,
            "--words",
            MARY_WORDS,
            "-o",
            path_str(out),
        ]);
        assert!(output.status.success(), "{}", stderr(&output));
        assert!(
            stderr(&output).contains("56 frames at 30 fps"),
            "{}",
            stderr(&output)
        );
    }
    let motion = Motion::read(&bvh).unwrap();
    let rest = Motion::read(Path::new(GENEA_REST)).unwrap();
    assert!(motion.skeleton.same_hierarchy(&rest.skeleton));
    assert_eq!(motion.frame_count(), 56);
    assert!((motion.fps() - 30.0).abs() < 1e-9);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 56);
    for (frame, line) in lines.iter().enumerate() {
        assert_eq!(line["type"], "pose");
        assert_eq!(line["frame"], frame);
        assert_eq!(line["rotations"].as_array().unwrap().len(), 83);
        // The BVH's root channels (position, then Z X Y rotation) are the
        // line's root and first rotation, to the BVH's six decimals.
        let channels = motion.frame(frame);
        let root = line["root"].as_array().unwrap();
        let zxy = line["rotations"][0].as_array().unwrap();
        for (value, expected) in root.iter().chain(zxy).zip(channels) {
            assert!(
                (value.as_f64().unwrap() - expected).abs() < 1e-5,
                "frame {frame}"
            );
        }
    }
}

#[test]
fn generate_rotation_formats_and_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("b.jsonl");
    let output = recell(&[
        "generate",
        BOBBY_WAV,
        "--rotation",
        "quat_xyzw",
        "-o",
        path_str(&out),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let first: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(&out)
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(first["rotations"][5].as_array().unwrap().len(), 4);

    let message = failure(&[
        "generate",
        BOBBY_WAV,
        "--rotation",
        "euler",
        "-o",
        path_str(&out),
    ]);
    assert!(
        message.contains("unknown rotation format \"euler\""),
        "{message}"
    );
    let message = failure(&["generate", "no-such.wav", "-o", path_str(&out)]);
    assert!(message.contains("no-such.wav"), "{message}");
    let message = failure(&[
        "generate",
        BOBBY_WAV,
        "--bundle",
        "no/such/bundle",
        "-o",
        path_str(&out),
    ]);
    assert!(message.contains("no/such/bundle"), "{message}");
    let words = write(dir.path(), "bad.tsv", b"0.5\t0.2\thello\n");
    let message = failure(&[
        "generate",
        BOBBY_WAV,
        "--words",
        path_str(&words),
        "-o",
        path_str(&out),
    ]);
    assert!(
        message.contains("bad.tsv") || message.contains("word 0"),
        "{message}"
    );
}

#[test]
fn bundle_info_reports_each_shipped_bundles_timing_as_the_library_computes_it() {
    for name in ["default", "low-latency"] {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models")
            .join(name);
        let output = recell(&["bundle-info", "--bundle", path_str(&dir)]);
        assert!(output.status.success(), "{}", stderr(&output));
        let info: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        let bundle = recell::model::Bundle::load(&dir).unwrap();
        assert_eq!(info["name"], bundle.name.as_str());
        assert_eq!(info["latency_frames"], bundle.latency_frames());
        assert_eq!(info["window"]["future"], bundle.future);
        assert_eq!(info["smoothing"]["lookahead"], bundle.smoothing.lookahead);
    }
}
