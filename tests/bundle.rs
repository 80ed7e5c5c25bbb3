//! Bundles that are damaged or inconsistent are refused with a message that
//! names the field or file; the checks run on copies of the default bundle.

mod cli_support;

use std::path::Path;

use cli_support::edited_default_bundle as edited;
use recell::model::Model;
use serde_json::{Value, json};

fn refusal(edit: impl FnOnce(&mut Value, &Path)) -> String {
    let dir = edited(edit);
    Model::load(dir.path(), &[1]).unwrap_err().to_string()
}

fn assert_names(message: &str, needles: &[&str]) {
    for needle in needles {
        assert!(message.contains(needle), "{needle:?} not in: {message}");
    }
}

#[test]
fn an_intact_copy_loads() {
    let dir = edited(|_, _| {});
    Model::load(dir.path(), &[1, 4]).unwrap();
}

#[test]
fn a_level_normaliser_loads_and_a_bad_one_is_named() {
    let level = serde_json::to_value(recell::audio::LevelConfig::default()).unwrap();
    let dir = edited(|b, _| b["audio"]["level"] = level.clone());
    Model::load(dir.path(), &[1]).unwrap();
    let message = refusal(|b, _| {
        b["audio"]["level"] = level.clone();
        b["audio"]["level"]["window_seconds"] = json!(0.0);
    });
    assert_names(&message, &["field audio", "level.window_seconds", "not 0"]);
}

#[test]
fn a_missing_bundle_is_named() {
    let message = Model::load(Path::new("no/such/bundle"), &[1])
        .unwrap_err()
        .to_string();
    assert_names(&message, &["no/such/bundle", "bundle.json"]);
}

#[test]
fn an_unknown_format_version_is_named() {
    let message = refusal(|b, _| b["format_version"] = json!(2));
    assert_names(&message, &["format_version is 2", "reads version 1"]);
}

#[test]
fn a_missing_graph_file_is_named() {
    let message = refusal(|_, dir| std::fs::remove_file(dir.join("step.onnx")).unwrap());
    assert_names(
        &message,
        &["graphs.step.file", "step.onnx", "does not exist"],
    );
}

#[test]
fn a_wrong_type_names_its_field() {
    let message = refusal(|b, _| b["window"]["past"] = json!("thirty"));
    assert_names(&message, &["window.past"]);
}

#[test]
fn dimensions_that_disagree_are_named() {
    let message = refusal(|b, _| b["latent_size"] = json!(61));
    assert_names(&message, &["graphs.step.inputs[2].shape", "previous", "61"]);
    let message = refusal(|b, _| b["input"]["width"] = json!(54));
    assert_names(&message, &["input.width", "54"]);
    let message = refusal(|b, _| {
        b["pose"]["minimum"]
            .as_array_mut()
            .unwrap()
            .pop()
            .map(drop)
            .unwrap()
    });
    assert_names(
        &message,
        &["pose", "minimum has 123 values for 124 kept channels"],
    );
}

#[test]
fn a_vocabulary_file_that_disagrees_is_named() {
    let message = refusal(|b, _| {
        b["text"]["vocabulary"]
            .as_array_mut()
            .unwrap()
            .push(json!("!"))
    });
    assert_names(&message, &["vocab.json", "different symbols"]);
}

/// bundle.json consistent with itself, but not with the graph files: one
/// more vocabulary symbol makes the declared frame one column wider than
/// frame_encoder.onnx takes.
#[test]
fn a_vocabulary_that_does_not_match_the_graphs_is_named() {
    let message = refusal(|b, dir| {
        b["text"]["vocabulary"]
            .as_array_mut()
            .unwrap()
            .push(json!("!"));
        let symbols = b["text"]["vocabulary"].clone();
        let vocab = json!({"format": "recell.vocab.v1", "symbols": symbols});
        std::fs::write(dir.join("vocab.json"), vocab.to_string()).unwrap();
        b["input"]["text_columns"] = json!([26, 55]);
        b["input"]["transcript_flag_column"] = json!(55);
        b["input"]["width"] = json!(56);
        b["graphs"]["frame_encoder"]["inputs"][0]["shape"] = json!(["batch", 56]);
    });
    assert_names(&message, &["frame_encoder.onnx"]);
}

#[test]
fn skeleton_and_pose_channels_must_agree() {
    let message = refusal(|b, _| {
        b["skeleton"]["joints"].as_array_mut().unwrap().pop();
    });
    assert_names(&message, &["pose.channels", "252 names", "249"]);
}

#[test]
fn a_window_that_disagrees_with_the_step_graph_is_named() {
    let message = refusal(|b, _| b["window"]["future"] = json!(5));
    assert_names(&message, &["graphs.step.inputs", "future_reversed"]);
}

#[test]
fn the_smoothing_lookahead_sets_the_latency_and_stays_inside_its_window() {
    let centred = edited(|_, _| {});
    let causal = edited(|b, _| b["smoothing"]["lookahead"] = json!(0));
    let latency = |dir: &tempfile::TempDir| {
        Model::load(dir.path(), &[1])
            .unwrap()
            .bundle
            .latency_frames()
    };
    assert_eq!(latency(&centred) - latency(&causal), 4);
    let message = refusal(|b, _| b["smoothing"]["lookahead"] = json!(9));
    assert_names(
        &message,
        &["smoothing.lookahead: 9 frames", "window has only 9"],
    );
}
