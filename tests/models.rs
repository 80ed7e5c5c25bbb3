//! Several models served at once over a real socket: `start.model` picks
//! one, `ready` names it with its latency, every session's poses are exactly
//! what `generate` makes with its own model (sessions of different models
//! streaming side by side never share a batch), `/v1/model` lists them all,
//! and a model that is not there is a `bad_start` listing those that are.

mod client;

use std::path::Path;
use std::sync::{Arc, OnceLock};

use serde_json::{Value, json};

use client::{Client, Closed, TestServer, http_get, stream_wav};
use recell::model::Model;
use recell::server::{BundleDir, NamedModel, ServerConfig};
use recell::stream::{RotationFormat, generate};

const BOBBY: &str = "tests/data/speech/bobby.wav";
const LOW_LATENCY: &str = "models/low-latency";

fn models() -> &'static [NamedModel] {
    static MODELS: OnceLock<Vec<NamedModel>> = OnceLock::new();
    MODELS.get_or_init(|| {
        ["models/default", LOW_LATENCY]
            .iter()
            .map(|dir| {
                let bundle = BundleDir::parse(dir).unwrap();
                NamedModel::load(&bundle, &[1, 2, 4, 8]).unwrap()
            })
            .collect()
    })
}

fn model(name: &str) -> Arc<Model> {
    let named = models().iter().find(|m| m.name == name).unwrap();
    named.model.clone()
}

async fn server() -> TestServer {
    let config = ServerConfig::from_flags(["--max-cpu-load", "0"]).unwrap();
    TestServer::serving(config, models().to_vec()).await
}

fn start(model: Option<&str>) -> Value {
    let mut start = json!({"type": "start", "sample_rate": 48000, "encoding": "pcm_s16le",
                           "rotation": "quat_xyzw"});
    if let Some(model) = model {
        start["model"] = json!(model);
    }
    start
}

fn offline(model: &Arc<Model>) -> Vec<String> {
    let pcm = recell::audio::read_wav(Path::new(BOBBY)).unwrap();
    let generated = generate(model, &pcm, None, RotationFormat::QuatXyzw, None).unwrap();
    generated.poses.iter().map(|p| p.to_json()).collect()
}

#[tokio::test]
async fn each_session_gets_the_model_it_names_and_its_latency() {
    let server = server().await;
    // The two models' sessions stream side by side.
    let (default, low) = tokio::join!(
        stream_wav(&server, BOBBY, start(None)),
        stream_wav(&server, BOBBY, start(Some("low-latency")))
    );
    for ((ready, transcript), name) in [(default, "default"), (low, "low-latency")] {
        let model = model(name);
        assert_eq!(ready["model"], name);
        assert_eq!(ready["latency_frames"], model.bundle.latency_frames());
        assert_eq!(ready["latency_ms"], model.bundle.latency_ms());
        assert_eq!(transcript.closed, Closed::Code(1000));
        assert_eq!(transcript.pose_lines(), offline(&model), "model {name}");
    }
    assert_ne!(
        model("default").bundle.latency_frames(),
        model("low-latency").bundle.latency_frames()
    );
    server.stop().await;
}

#[tokio::test]
async fn the_model_description_lists_every_model_the_default_first() {
    let server = server().await;
    let (status, body) = http_get(server.addr, "/v1/model").await;
    assert_eq!(status, 200);
    let description: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(description["default_model"], "default");
    assert_eq!(description["name"], "default");
    let listed = description["models"].as_array().unwrap();
    let names: Vec<&str> = listed.iter().map(|m| m["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["default", "low-latency"]);
    for entry in listed {
        let bundle = &model(entry["name"].as_str().unwrap()).bundle;
        assert_eq!(entry["latency_frames"], bundle.latency_frames());
        assert_eq!(entry["latency_ms"], bundle.latency_ms());
        assert_eq!(
            entry["window"],
            json!({"past": bundle.past, "future": bundle.future})
        );
        assert_eq!(entry["targets"].as_array().unwrap().len(), 3);
    }
    server.stop().await;
}

#[tokio::test]
async fn an_unknown_model_is_a_bad_start_that_lists_the_models() {
    let server = server().await;
    let mut client = Client::connect(&server.url()).await;
    client.send_json(start(Some("fast"))).await;
    let transcript = client.until_closed().await;
    let error = transcript.error().unwrap();
    assert_eq!(error["code"], "bad_start");
    let message = error["message"].as_str().unwrap();
    assert!(
        message
            .contains("`model` 'fast' is not a model of this server; it has default, low-latency"),
        "{message}"
    );
    assert_eq!(transcript.closed, Closed::Code(4001));
    // The server carries on.
    let (ready, transcript) = stream_wav(&server, BOBBY, start(Some("default"))).await;
    assert_eq!(ready["model"], "default");
    assert_eq!(transcript.closed, Closed::Code(1000));
    server.stop().await;
}

#[test]
fn two_models_of_one_name_stop_the_server_before_it_serves() {
    let twice = vec![models()[0].clone(), models()[0].clone()];
    let config = ServerConfig::from_flags(["--max-cpu-load", "0"]).unwrap();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let error = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        recell::server::run(config, twice, listener, std::future::pending())
            .await
            .unwrap_err()
    });
    assert!(
        error.to_string().contains("two models are named 'default'"),
        "{error}"
    );
}

#[tokio::test]
async fn recell_stream_asks_for_the_model_it_is_given_and_says_which_served_it() {
    let server = server().await;
    let out = tempfile::tempdir().unwrap();
    let streamed = out.path().join("streamed.jsonl");
    let args = [
        "stream",
        BOBBY,
        "--url",
        &server.url(),
        "--send-speed",
        "fastest",
        "--rotation",
        "quat_xyzw",
        "--model",
        "low-latency",
        "--jsonl",
    ]
    .map(String::from);
    let jsonl = streamed.clone();
    let output = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_recell"))
            .args(args)
            .arg(jsonl)
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let said = String::from_utf8(output.stderr).unwrap();
    assert!(output.status.success(), "{said}");
    let latency = model("low-latency").bundle.latency_frames();
    assert!(
        said.contains(&format!("with model low-latency (poses {latency} frames")),
        "{said}"
    );
    assert_eq!(
        client::read_lines(&streamed),
        offline(&model("low-latency"))
    );
    server.stop().await;
}
