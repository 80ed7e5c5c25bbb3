//! Retargeted streams over a real socket: a `start` that names a rig the
//! server was given (`--target NAME=RIG`) or carries a skeleton of its own
//! gets a `ready` describing that skeleton and poses on it, exactly those of
//! `generate` with the same target; every bad target is a `bad_start` (4001)
//! naming what was wrong, and the sessions beside it carry on.

mod client;

use std::path::Path;
use std::sync::{Arc, OnceLock};

use serde_json::{Value, json};

use client::{Client, Closed, TestServer, http_get, stream_wav, wav_bytes};
use recell::model::Model;
use recell::motion::load_skeleton;
use recell::motion::retarget::{JointMap, Retargeter};
use recell::server::ServerConfig;
use recell::server::protocol::pose_from_binary;
use recell::stream::{RotationFormat, generate};

const UNITY_APOSE: &str = "models/rigs/unity-apose.bvh";
const MIXAMO: &str = "models/rigs/mixamo-tpose.bvh";
const MIXAMO_GLB: &str = "models/rigs/mixamo-blender.glb";
const BOBBY: &str = "tests/data/speech/bobby.wav";

fn model() -> Arc<Model> {
    static MODEL: OnceLock<Arc<Model>> = OnceLock::new();
    MODEL
        .get_or_init(|| Arc::new(Model::load(Path::new("models/default"), &[1, 2, 4, 8]).unwrap()))
        .clone()
}

async fn server(flags: &[&str]) -> TestServer {
    let mut flags: Vec<String> = flags.iter().map(|f| f.to_string()).collect();
    for flag in ["--max-cpu-load", "0", "--target"] {
        flags.push(flag.to_string());
    }
    flags.push(format!("unity={UNITY_APOSE}"));
    flags.push("--target".to_string());
    flags.push(format!("mixamo={MIXAMO}"));
    let config = ServerConfig::from_flags(flags).unwrap();
    TestServer::start(config, model()).await
}

fn start(target: Value, pose_format: &str) -> Value {
    json!({"type": "start", "sample_rate": 48000, "encoding": "pcm_s16le",
           "rotation": "quat_xyzw", "pose_format": pose_format, "target": target})
}

fn offline(retargeter: Retargeter) -> Vec<recell::stream::Pose> {
    let pcm = recell::audio::read_wav(Path::new(BOBBY)).unwrap();
    generate(
        &model(),
        &pcm,
        None,
        RotationFormat::QuatXyzw,
        Some(Arc::new(retargeter)),
    )
    .unwrap()
    .poses
}

fn joint_names(skeleton: &Value) -> Vec<String> {
    skeleton["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["name"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test]
async fn a_named_target_streams_exactly_what_generate_writes() {
    let server = server(&[]).await;
    let (ready, transcript) = stream_wav(&server, BOBBY, start(json!("unity"), "json")).await;
    assert_eq!(ready["target"], "unity");
    let rig = load_skeleton(Path::new(UNITY_APOSE)).unwrap();
    assert_eq!(joint_names(&ready["skeleton"]), joint_names(&rig.to_json()));
    assert!(matches!(transcript.closed, Closed::Code(1000)));
    let expected: Vec<String> =
        offline(Retargeter::load(&model().bundle.skeleton, Path::new(UNITY_APOSE), None).unwrap())
            .iter()
            .map(|p| p.to_json())
            .collect();
    assert_eq!(transcript.pose_lines(), expected);
    let (_, description) = http_get(server.addr, "/v1/model").await;
    let description: Value = serde_json::from_str(&description).unwrap();
    assert_eq!(
        description["targets"],
        json!([{"name": "mixamo", "joints": 55}, {"name": "unity", "joints": 55}])
    );
    server.stop().await;
}

#[tokio::test]
async fn a_skeleton_sent_in_start_with_its_own_map_gets_binary_poses_on_it() {
    let server = server(&[]).await;
    let rig = load_skeleton(Path::new(MIXAMO)).unwrap();
    let map = json!({"b_root": "mixamorig:Hips", "b_spine3": "mixamorig:Spine2",
                     "b_l_arm": "mixamorig:LeftArm", "b_l_forearm": "mixamorig:LeftForeArm"});
    let target = json!({"skeleton": rig.to_json(), "map": map});
    let (ready, transcript) = stream_wav(&server, BOBBY, start(target, "binary")).await;
    assert_eq!(ready["target"], "inline");
    assert_eq!(ready["skeleton"], rig.to_json());
    let source = &model().bundle.skeleton;
    let joint_map = JointMap::from_json(&map.to_string(), source, &rig).unwrap();
    let expected = offline(Retargeter::new(source, &rig, &joint_map).unwrap());
    let received = transcript.binary_frames();
    assert_eq!(received.len(), expected.len());
    for (bytes, pose) in received.iter().zip(&expected) {
        let (frame, values) = pose_from_binary(bytes).unwrap();
        assert_eq!(frame, pose.frame);
        let expected: Vec<f32> = pose.root.iter().chain(&pose.rotations).copied().collect();
        assert_eq!(values, expected);
    }
    server.stop().await;
}

#[tokio::test]
async fn a_gltf_rig_sent_inline_keeps_its_rest_rotations_on_the_wire() {
    let server = server(&[]).await;
    let rig = load_skeleton(Path::new(MIXAMO_GLB)).unwrap();
    let (ready, transcript) = stream_wav(
        &server,
        BOBBY,
        start(json!({"skeleton": rig.to_json()}), "json"),
    )
    .await;
    assert_eq!(ready["skeleton"], rig.to_json());
    let shoulder = ready["skeleton"]["joints"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["name"] == "mixamorig:LeftShoulder")
        .unwrap();
    assert_eq!(shoulder["rest_rotation"].as_array().map(Vec::len), Some(4));
    let expected: Vec<String> =
        offline(Retargeter::load(&model().bundle.skeleton, Path::new(MIXAMO_GLB), None).unwrap())
            .iter()
            .map(|p| p.to_json())
            .collect();
    assert_eq!(transcript.pose_lines(), expected);
    server.stop().await;
}

/// The `error` a start with this target gets, after checking its close.
async fn refusal(server: &TestServer, target: Value) -> String {
    let mut client = Client::connect(&server.url()).await;
    client.send_json(start(target, "json")).await;
    let transcript = client.until_closed().await;
    let error = transcript.error().expect("an error message").clone();
    assert_eq!(error["code"], "bad_start", "{error}");
    assert!(matches!(transcript.closed, Closed::Code(4001)));
    error["message"].as_str().unwrap().to_string()
}

fn joint(name: &str, parent: Option<&str>) -> Value {
    json!({"name": name, "parent": parent, "offset": [0, 10, 0],
           "channels": ["Zrotation", "Xrotation", "Yrotation"], "end_site": null})
}

#[tokio::test]
async fn bad_targets_are_refused_with_what_was_wrong_and_others_carry_on() {
    let server = server(&["--max-target-joints", "54"]).await;
    // A session beside the bad ones, streaming throughout.
    let (mut neighbour, _) = Client::open(&server.url(), start(json!("mixamo"), "json")).await;
    let audio = wav_bytes(BOBBY);
    let (first_half, second_half) = audio.split_at(audio.len() / 2);
    neighbour.send_audio(first_half).await;

    let skeleton = |joints: Vec<Value>| json!({"skeleton": {"joints": joints}});
    let rig = load_skeleton(Path::new(UNITY_APOSE)).unwrap().to_json();
    let cases = [
        (
            json!("robot"),
            "`target` 'robot' is not a target of this server; it has mixamo, unity",
        ),
        (json!(3), "must be the name of a server target or an object"),
        (
            json!({"skeleton": rig}),
            "the skeleton has 55 joints; this server takes at most 54 (--max-target-joints)",
        ),
        (json!({"bones": []}), "unknown field `bones`"),
        (
            skeleton(vec![
                joint("Hips", Some("Spine")),
                joint("Spine", Some("Hips")),
            ]),
            "joints Hips -> Spine -> Hips form a cycle",
        ),
        (
            skeleton(vec![joint("Hips", None), joint("Head", Some("Neck"))]),
            "parent 'Neck' is not a joint of the skeleton",
        ),
        (
            skeleton(vec![joint("Body", None), joint("Thing", Some("Body"))]),
            "nothing in the target maps to the source skeleton",
        ),
        (
            skeleton(vec![joint("Chest", None), joint("Head", Some("Chest"))]),
            "no target joint is mapped to the source's hips 'b_root'",
        ),
        (
            skeleton(vec![{
                let mut hips = joint("Hips", None);
                hips["rest_rotation"] = json!([0, 0, 0, 0]);
                hips
            }]),
            "joint 'Hips': rest_rotation [0.0, 0.0, 0.0, 0.0] is not a rotation",
        ),
        (
            json!({"skeleton": {"joints": [joint("Hips", None)]}, "map": {"b_nose": "Hips"}}),
            "joint map: 'b_nose' is not a joint of the source skeleton",
        ),
    ];
    for (target, expected) in cases {
        let message = refusal(&server, target.clone()).await;
        assert!(message.contains(expected), "{target}: {message}");
    }

    neighbour.send_audio(second_half).await;
    neighbour.send_json(json!({"type": "end"})).await;
    let transcript = neighbour.until_closed().await;
    assert!(matches!(transcript.closed, Closed::Code(1000)));
    let expected =
        offline(Retargeter::load(&model().bundle.skeleton, Path::new(MIXAMO), None).unwrap());
    assert_eq!(transcript.pose_lines().len(), expected.len());
    server.stop().await;
}

#[test]
fn a_bad_target_flag_stops_the_server_before_it_serves() {
    let config = ServerConfig::from_flags(["--target", "x=no-such-rig.bvh"]).unwrap();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let error = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        recell::server::run(
            config,
            vec![model().into()],
            listener,
            std::future::pending(),
        )
        .await
        .unwrap_err()
    });
    let message = format!("{error:#}");
    assert!(
        message.contains("--target x") && message.contains("no-such-rig.bvh"),
        "{message}"
    );
}

#[tokio::test]
async fn the_protocol_examples_of_targets_are_accepted() {
    let server = server(&[]).await;
    for (example, target, joints) in [
        ("start-target.json", "mixamo", 55),
        ("start-target-inline.json", "inline", 3),
    ] {
        let (_, ready) = Client::open(&server.url(), client::example(example)).await;
        assert_eq!(ready["target"], target, "{example}");
        assert_eq!(joint_names(&ready["skeleton"]).len(), joints, "{example}");
    }
    server.stop().await;
}
