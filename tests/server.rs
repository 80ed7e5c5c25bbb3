//! The server over real sockets on 127.0.0.1: full sessions equal offline
//! generation, many sessions at once, every documented bad input with its
//! error and close code (proto/examples/bad-inputs.json) beside a good
//! session, the limits at their edges, API keys and origins, metrics, and
//! shutdown.

mod client;

use std::path::Path;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use serde_json::{Value, json};
use tokio::time::Instant;

use client::{
    Client, Closed, TestServer, example, generated_lines, http_get, http_get_with, silence_s16,
    wav_bytes,
};
use recell::client::load::LoadPlan;
use recell::model::Model;
use recell::server::ServerConfig;
use recell::server::protocol::{ErrorCode, PoseFormat};
use recell::stream::{RotationFormat, generate};
use recell::text::read_transcript;

fn model() -> Arc<Model> {
    static MODEL: OnceLock<Arc<Model>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            Arc::new(Model::load(Path::new("models/default"), &[1, 8, 32, 128]).unwrap())
        })
        .clone()
}

/// A server in this process, beside the other tests' servers: its CPU time
/// is theirs too, so admission by measured load is off unless a test sets it.
async fn server(flags: &[&str]) -> TestServer {
    let mut flags = flags.to_vec();
    if !flags.contains(&"--max-cpu-load") {
        flags.extend(["--max-cpu-load", "0"]);
    }
    let config = ServerConfig::from_flags(flags).unwrap();
    TestServer::start(config, model()).await
}

/// A start for 16-bit mono audio at 48 kHz without a transcript.
fn no_transcript() -> Value {
    json!({"type": "start", "sample_rate": 48000, "encoding": "pcm_s16le"})
}

fn words_message(path: &str) -> Vec<Value> {
    read_transcript(Path::new(path))
        .unwrap()
        .iter()
        .map(|w| json!({"word": w.word, "start": w.start, "end": w.end}))
        .collect()
}

/// Chunk sizes from a fixed linear congruential sequence, 1..4000 bytes of
/// whole 16-bit samples.
fn chunk_sizes(seed: u64) -> impl Iterator<Item = usize> {
    let mut state = seed;
    std::iter::repeat_with(move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        2 * (1 + (state >> 33) as usize % 2000)
    })
}

#[tokio::test]
async fn a_session_gives_exactly_what_generate_gives() {
    let server = server(&[]).await;
    let expected = generated_lines(
        "tests/data/speech/mary.wav",
        Some("tests/data/speech/mary.TextGrid"),
        "euler_zxy_deg",
    );
    let words = words_message("tests/data/speech/mary.TextGrid");
    let (first, rest) = words.split_at(words.len() / 2);
    let mut client = Client::connect(&server.url()).await;
    client.send_example("start.json").await;
    let ready = client.json().await;
    assert_eq!(ready["type"], "ready");
    assert_eq!(ready["protocol"], "recell.v1");
    assert_eq!(ready["latency_frames"], 34);
    assert_eq!(ready["latency_ms"], 1000.0 * 34.0 / 30.0);
    assert_eq!(ready["skeleton"]["joints"].as_array().unwrap().len(), 83);
    // The later half of the words first, the rest in the middle of the audio.
    client
        .send_json(json!({"type": "words", "words": rest}))
        .await;
    let audio = wav_bytes("tests/data/speech/mary.wav");
    let mut at = 0;
    let mut chunks = 0;
    for (index, size) in chunk_sizes(7).enumerate() {
        if at >= audio.len() {
            break;
        }
        let end = (at + size).min(audio.len());
        client.send_audio(&audio[at..end]).await;
        at = end;
        chunks += 1;
        if index == 3 {
            client
                .send_json(json!({"type": "words", "words": first}))
                .await;
        }
    }
    client.send_example("end.json").await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.closed, Closed::Code(1000));
    assert_same_lines(&transcript.pose_lines(), &expected);
    let end = transcript.end().expect("an end message");
    assert_eq!(end["frames"], expected.len());
    assert!((end["audio_seconds"].as_f64().unwrap() - 1.8696875).abs() < 1e-9);
    assert_stages_account_for_the_latency(&server, expected.len(), chunks).await;
    server.stop().await;
}

/// Where the frames of the one session a server served spent their time:
/// every audio chunk passed the input queue, every frame each stage of its
/// path (its last step runs once `end` is in, so every pose comes from a
/// step), waiting for its tick before or after `end`; and the stages of a
/// frame add up to the latency it added.
async fn assert_stages_account_for_the_latency(server: &TestServer, frames: usize, chunks: usize) {
    let input_queue = stage_metric(server, "count", "input_queue").await;
    assert_eq!(input_queue, chunks as f64);
    let mut in_stages = 0.0;
    for stage in ["tick", "delivery", "pacing_hold", "encode", "write"] {
        let count = stage_metric(server, "count", stage).await;
        assert_eq!(count, frames as f64, "{stage}");
        in_stages += stage_metric(server, "sum", stage).await;
    }
    let (live, tail) = (
        stage_metric(server, "count", "wait_for_tick").await,
        stage_metric(server, "count", "wait_after_end").await,
    );
    // The model looks 34 frames ahead: those are the steps `end` makes due.
    assert_eq!((live + tail, tail), (frames as f64, 34.0));
    assert_eq!(
        stage_metric(server, "count", "audio_hold").await,
        frames as f64
    );
    for stage in ["audio_hold", "wait_for_tick", "wait_after_end"] {
        in_stages += stage_metric(server, "sum", stage).await;
    }
    // One frame's stages run back to back from the arrival of its audio to
    // its pose written: together they are the latency it added.
    let added = server.metric("recell_added_latency_seconds_sum").await;
    assert!(
        in_stages > 0.0 && (in_stages - added).abs() < 1e-6 * frames as f64,
        "{in_stages} s in stages, {added} s added"
    );
}

async fn stage_metric(server: &TestServer, part: &str, stage: &str) -> f64 {
    let name = format!("recell_frame_stage_seconds_{part}{{stage=\"{stage}\"}}");
    server.metric(&name).await
}

#[tokio::test]
async fn binary_poses_and_other_rotations_carry_the_same_values() {
    let server = server(&[]).await;
    let expected = generated_lines("tests/data/speech/bobby.wav", None, "quat_xyzw");
    let mut client = Client::connect(&server.url()).await;
    client
        .send_json(
            json!({"type": "start", "sample_rate": 48000, "encoding": "pcm_s16le",
                          "pose_format": "binary", "rotation": "quat_xyzw"}),
        )
        .await;
    let ready = client.json().await;
    assert_eq!(ready["pose_format"], "binary");
    client
        .send_audio(&wav_bytes("tests/data/speech/bobby.wav"))
        .await;
    client.send_example("end.json").await;
    let transcript = client.until_closed().await;
    let frames = transcript.binary_frames();
    assert_eq!(frames.len(), expected.len());
    for (bytes, line) in frames.iter().zip(&expected) {
        let pose: Value = serde_json::from_str(line).unwrap();
        let floats: Vec<f32> = bytes[8..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(u32::from_le_bytes(bytes[..4].try_into().unwrap()), 1);
        assert_eq!(
            u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as u64,
            pose["frame"].as_u64().unwrap()
        );
        assert_eq!(
            floats[0] as f64,
            pose["time"].as_f64().unwrap() as f32 as f64
        );
        let json_values: Vec<f32> = pose["root"]
            .as_array()
            .unwrap()
            .iter()
            .chain(
                pose["rotations"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .flat_map(|r| r.as_array().unwrap()),
            )
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(&floats[1..], &json_values[..]);
    }
    server.stop().await;
}

#[tokio::test]
async fn a_hundred_concurrent_sessions_get_every_frame_in_order() {
    let server = server(&[]).await;
    let pcm = recell::audio::read_wav(Path::new("tests/data/speech/bobby.wav")).unwrap();
    let expected: Vec<String> = generate(&model(), &pcm, None, RotationFormat::EulerZxyDeg, None)
        .unwrap()
        .poses
        .iter()
        .map(|p| p.to_json())
        .collect();
    let audio = Arc::new(wav_bytes("tests/data/speech/bobby.wav"));
    let url = server.url();
    let sessions: Vec<_> = (0..100)
        .map(|index| {
            let (audio, url) = (audio.clone(), url.clone());
            tokio::spawn(async move {
                let mut client = Client::connect(&url).await;
                client.send_json(no_transcript()).await;
                assert_eq!(client.json().await["type"], "ready");
                // 20 ms chunks, each session cut differently.
                let offset = 2 * (index * 97 % 960);
                client.send_audio(&audio[..offset]).await;
                for chunk in audio[offset..].chunks(1920) {
                    client.send_audio(chunk).await;
                }
                client.send_example("end.json").await;
                client.until_closed().await
            })
        })
        .collect();
    for session in sessions {
        let transcript = session.await.unwrap();
        assert_eq!(transcript.closed, Closed::Code(1000));
        let lines = transcript.pose_lines();
        let frames: Vec<u64> = lines
            .iter()
            .map(|l| {
                serde_json::from_str::<Value>(l).unwrap()["frame"]
                    .as_u64()
                    .unwrap()
            })
            .collect();
        assert_eq!(frames, (0..expected.len() as u64).collect::<Vec<_>>());
        assert_same_lines(&lines, &expected);
    }
    assert_eq!(
        server.metric("recell_sessions_completed_total").await,
        100.0
    );
    assert_eq!(
        server.metric("recell_frames_emitted_total").await,
        100.0 * expected.len() as f64
    );
    assert_eq!(server.metric("recell_sessions_active").await, 0.0);
    server.stop().await;
}

/// A message of the bad-input table.
async fn send_case_message(client: &mut Client, message: &Value) {
    if let Some(file) = message["example"].as_str() {
        client.send_example(file).await;
    } else if let Some(value) = message.get("json") {
        client.send_json(value.clone()).await;
    } else if let Some(text) = message["text"].as_str() {
        client.send_text(text).await;
    } else if let Some(bytes) = message["bytes"].as_u64() {
        client.send_audio(&vec![0; bytes as usize]).await;
    } else if let Some(seconds) = message["silence_seconds"].as_f64() {
        client.send_audio(&silence_s16(48000, seconds)).await;
    } else {
        panic!("unknown message in bad-inputs.json: {message}");
    }
}

#[tokio::test]
async fn every_documented_bad_input_gets_its_error_and_close_code() {
    let server = server(&[]).await;
    let expected = generated_lines("tests/data/speech/mary.wav", None, "euler_zxy_deg");
    // A good session streams at real-time pace through all the bad ones.
    let good = {
        let url = server.url();
        tokio::spawn(async move {
            let (mut client, _) = Client::open(&url, no_transcript()).await;
            client
                .send_paced(&wav_bytes("tests/data/speech/mary.wav"), 1920, 48000 * 2)
                .await;
            client.send_example("end.json").await;
            client.until_closed().await
        })
    };
    let table: Value =
        serde_json::from_str(&std::fs::read_to_string("proto/examples/bad-inputs.json").unwrap())
            .unwrap();
    let cases = table["cases"].as_array().unwrap();
    for case in cases {
        let name = case["case"].as_str().unwrap();
        let mut client = Client::connect(&server.url()).await;
        for message in case["send"].as_array().unwrap() {
            send_case_message(&mut client, message).await;
        }
        let transcript = client.until_closed().await;
        let error = transcript
            .error()
            .unwrap_or_else(|| panic!("{name}: no error message in {:?}", transcript.messages));
        assert_eq!(error["code"], case["error"], "{name}: {error}");
        assert!(!error["message"].as_str().unwrap().is_empty(), "{name}");
        let close = case["close"].as_u64().unwrap() as u16;
        assert_eq!(transcript.closed, Closed::Code(close), "{name}");
    }
    let good = good.await.unwrap();
    assert_eq!(good.closed, Closed::Code(1000));
    assert_same_lines(&good.pose_lines(), &expected);
    let mut failed = 0.0;
    for code in cases.iter().map(|c| c["error"].as_str().unwrap()) {
        failed += 1.0;
        let counted = server
            .metric(&format!(
                "recell_sessions_failed_total{{reason=\"{code}\"}}"
            ))
            .await;
        assert!(counted >= 1.0, "{code} not counted");
    }
    let codes: std::collections::BTreeSet<&str> =
        cases.iter().map(|c| c["error"].as_str().unwrap()).collect();
    let mut total = 0.0;
    for code in codes {
        total += server
            .metric(&format!(
                "recell_sessions_failed_total{{reason=\"{code}\"}}"
            ))
            .await;
    }
    assert_eq!(total, failed);
    server.stop().await;
}

#[tokio::test]
async fn protocol_md_documents_every_error_and_close_code() {
    let doc = std::fs::read_to_string("proto/PROTOCOL.md").unwrap();
    for code in ErrorCode::ALL {
        let row = format!("| `{}` | {} |", code.name(), code.close_code());
        assert!(doc.contains(&row), "PROTOCOL.md lacks the row {row}");
    }
}

#[tokio::test]
async fn messages_at_the_size_limit_pass_and_one_byte_more_closes_1009() {
    let server = server(&["--max-message-bytes", "16000"]).await;
    let (mut client, _) = Client::open(&server.url(), example("start.json")).await;
    client.send_audio(&vec![0; 16000]).await;
    client.send_example("end.json").await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.closed, Closed::Code(1000));
    assert_eq!(transcript.end().unwrap()["frames"], 5);

    let (mut client, _) = Client::open(&server.url(), example("start.json")).await;
    client.send_audio(&vec![0; 16002]).await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.error().unwrap()["code"], "message_too_large");
    assert_eq!(transcript.closed, Closed::Code(1009));
    server.stop().await;
}

#[tokio::test]
async fn session_length_limit_at_its_edge() {
    let server = server(&["--max-session-seconds", "1"]).await;
    let (mut client, _) = Client::open(&server.url(), example("start.json")).await;
    client.send_audio(&silence_s16(48000, 1.0)).await;
    client.send_example("end.json").await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.closed, Closed::Code(1000));
    assert_eq!(transcript.end().unwrap()["frames"], 30);

    let (mut client, _) = Client::open(&server.url(), example("start.json")).await;
    client.send_audio(&silence_s16(48000, 1.0)).await;
    client.send_audio(&[0, 0]).await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.error().unwrap()["code"], "session_too_long");
    assert_eq!(transcript.closed, Closed::Code(4007));
    server.stop().await;
}

#[tokio::test]
async fn sample_rate_and_channel_limits_at_their_edges() {
    let server = server(&[
        "--min-sample-rate",
        "16000",
        "--max-sample-rate",
        "48000",
        "--max-channels",
        "2",
    ])
    .await;
    for (rate, channels, accepted) in [
        (16000, 1, true),
        (48000, 2, true),
        (15999, 1, false),
        (48001, 1, false),
        (16000, 3, false),
    ] {
        let mut client = Client::connect(&server.url()).await;
        client
            .send_json(json!({"type": "start", "sample_rate": rate, "encoding": "pcm_f32le", "channels": channels}))
            .await;
        let reply = client.json().await;
        if accepted {
            assert_eq!(reply["type"], "ready", "{rate} Hz, {channels} channel(s)");
        } else {
            assert_eq!(
                reply["code"], "bad_start",
                "{rate} Hz, {channels} channel(s)"
            );
        }
    }
    server.stop().await;
}

#[tokio::test]
async fn the_session_after_the_last_slot_is_refused_with_server_full() {
    let server = server(&["--max-sessions", "2"]).await;
    let (mut first, _) = Client::open(&server.url(), example("start.json")).await;
    let _second = Client::open(&server.url(), example("start.json")).await;
    assert_eq!(http_get(server.addr, "/readyz").await.0, 503);
    let mut third = Client::connect(&server.url()).await;
    let transcript = third.until_closed().await;
    assert_eq!(transcript.error().unwrap()["code"], "server_full");
    assert_eq!(transcript.closed, Closed::Code(4029));
    // A slot that comes back is taken again.
    first.send_example("end.json").await;
    first.until_closed().await;
    Client::open(&server.url(), example("start.json")).await;
    assert_eq!(
        server
            .metric("recell_sessions_rejected_total{reason=\"server_full\"}")
            .await,
        1.0
    );
    server.stop().await;
}

/// With a CPU limit below what one session costs, the server holds one
/// session at a time: the first is always admitted, the next is refused with
/// `server_full` naming the limit, and `/readyz` says full while it is open.
#[tokio::test]
async fn a_cpu_limit_below_one_session_holds_one_session_at_a_time() {
    let server = server(&["--max-cpu-load", "0.001"]).await;
    assert_eq!(http_get(server.addr, "/readyz").await.0, 200);
    let (mut first, _) = Client::open(&server.url(), example("start.json")).await;
    assert_eq!(
        http_get(server.addr, "/readyz").await,
        (503, "full\n".to_string())
    );
    let transcript = Client::connect(&server.url()).await.until_closed().await;
    let error = transcript.error().unwrap();
    assert_eq!(error["code"], "server_full");
    let message = error["message"].as_str().unwrap();
    assert!(
        message.contains("--max-cpu-load") && message.contains("the limit holds 0;"),
        "{message}"
    );
    assert_eq!(transcript.closed, Closed::Code(4029));
    first.send_example("end.json").await;
    first.until_closed().await;
    Client::open(&server.url(), example("start.json")).await;
    server.stop().await;
}

#[tokio::test]
async fn a_silent_client_is_closed_after_the_idle_timeout() {
    let server = server(&["--idle-timeout-seconds", "0.3"]).await;
    let (mut client, _) = Client::open(&server.url(), example("start.json")).await;
    // Audio every 0.1 s keeps the session; then silence ends it.
    for _ in 0..6 {
        client.send_audio(&silence_s16(48000, 0.1)).await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let waited = Instant::now();
    let transcript = client.until_closed().await;
    assert_eq!(transcript.error().unwrap()["code"], "idle_timeout");
    assert_eq!(transcript.closed, Closed::Code(4008));
    assert!(waited.elapsed() >= Duration::from_millis(190));
    server.stop().await;
}

#[tokio::test]
async fn the_server_pings_idle_sessions() {
    let server = server(&["--ping-seconds", "0.2"]).await;
    let (mut client, _) = Client::open(&server.url(), example("start.json")).await;
    let waited = Instant::now();
    client.wait_for_ping().await;
    assert!(waited.elapsed() >= Duration::from_millis(150));
    client.wait_for_ping().await;
    server.stop().await;
}

#[tokio::test]
async fn realtime_pacing_holds_poses_to_the_clock_and_refuses_audio_far_ahead() {
    let server = server(&["--max-audio-lead-seconds", "1.5"]).await;
    let start = json!({"type": "start", "sample_rate": 48000, "encoding": "pcm_s16le", "pacing": "realtime"});
    // 1.19 s at once is within the lead; the poses then come at 30 fps.
    let (mut client, _) = Client::open(&server.url(), start.clone()).await;
    let sent = Instant::now();
    client
        .send_audio(&wav_bytes("tests/data/speech/bobby.wav"))
        .await;
    client.send_example("end.json").await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.closed, Closed::Code(1000));
    let poses = transcript.poses_with_arrival();
    assert!(!poses.is_empty());
    for (pose, arrived) in &poses {
        let frame = pose["frame"].as_u64().unwrap();
        let due = Duration::from_secs_f64((frame + 1 + 34) as f64 / 30.0);
        assert!(
            *arrived >= sent + due - Duration::from_millis(5),
            "frame {frame} came early"
        );
    }
    // Two seconds at once are more than 1.5 s ahead.
    let (mut client, _) = Client::open(&server.url(), start).await;
    client.send_audio(&silence_s16(48000, 2.0)).await;
    let transcript = client.until_closed().await;
    assert_eq!(transcript.error().unwrap()["code"], "too_fast");
    assert_eq!(transcript.closed, Closed::Code(4009));
    server.stop().await;
}

#[tokio::test]
async fn a_client_that_stops_reading_is_closed_and_others_carry_on() {
    let server = server(&["--outbound-queue", "16", "--write-timeout-seconds", "0.5"]).await;
    let expected = generated_lines("tests/data/speech/bobby.wav", None, "euler_zxy_deg");
    let (mut reader_gone, _) = Client::open(&server.url(), no_transcript()).await;
    // Send a long stream and never read: the socket buffers fill, then the
    // outbound queue; the server gives up on this client alone.
    let stuck = tokio::spawn(async move {
        let minute = silence_s16(48000, 1.0);
        for _ in 0..3600 {
            if !reader_gone.try_send_audio(&minute).await {
                return true;
            }
        }
        false
    });
    let (mut good, _) = Client::open(&server.url(), no_transcript()).await;
    good.send_audio(&wav_bytes("tests/data/speech/bobby.wav"))
        .await;
    good.send_example("end.json").await;
    let transcript = good.until_closed().await;
    assert_same_lines(&transcript.pose_lines(), &expected);
    assert!(
        stuck.await.unwrap(),
        "the server never dropped the client that does not read"
    );
    assert_eq!(
        server
            .metric("recell_sessions_failed_total{reason=\"slow_reader\"}")
            .await,
        1.0
    );
    server.stop().await;
}

#[tokio::test]
async fn an_abrupt_disconnect_ends_only_that_session() {
    let server = server(&[]).await;
    let expected = generated_lines("tests/data/speech/bobby.wav", None, "euler_zxy_deg");
    let (mut quitter, _) = Client::open(&server.url(), no_transcript()).await;
    quitter
        .send_audio(&wav_bytes("tests/data/speech/mary.wav"))
        .await;
    drop(quitter);
    let (mut good, _) = Client::open(&server.url(), no_transcript()).await;
    good.send_audio(&wav_bytes("tests/data/speech/bobby.wav"))
        .await;
    good.send_example("end.json").await;
    assert_same_lines(&good.until_closed().await.pose_lines(), &expected);
    server.wait_for_metric("recell_sessions_active", 0.0).await;
    server.stop().await;
}

#[tokio::test]
async fn api_keys_from_header_or_token() {
    let server = server(&["--api-keys", "alpha,beta"]).await;
    let url = server.url();
    let refused = Client::refused(&url, &[]).await;
    assert_eq!(refused.0, 401);
    assert_eq!(
        serde_json::from_str::<Value>(&refused.1).unwrap()["code"],
        "unauthorized"
    );
    assert_eq!(
        Client::refused(&url, &[("authorization", "Bearer gamma")])
            .await
            .0,
        401
    );
    assert_eq!(
        Client::refused(&format!("{url}?token=alph"), &[]).await.0,
        401
    );
    for (url, headers) in [
        (url.clone(), vec![("authorization", "Bearer beta")]),
        (format!("{url}?token=alpha"), vec![]),
    ] {
        Client::open_with(&url, &headers, example("start.json")).await;
    }
    assert_eq!(
        server
            .metric("recell_sessions_rejected_total{reason=\"unauthorized\"}")
            .await,
        3.0
    );
    // A browser cannot read why its upgrade failed; the page asks again with
    // a plain request, which gets the refusal itself before any upgrade check.
    let (status, body) = http_get(server.addr, "/v1/stream?token=gamma").await;
    assert_eq!(status, 401);
    assert_eq!(
        serde_json::from_str::<Value>(&body).unwrap()["code"],
        "unauthorized"
    );
    let (status, _) = http_get(server.addr, "/v1/stream?token=alpha").await;
    assert!(
        (400..500).contains(&status) && status != 401,
        "a plain request with a good key: {status}"
    );
    server.stop().await;
}

#[tokio::test]
async fn pages_from_other_origins_are_refused_unless_listed() {
    let server = server(&["--allowed-origins", "https://game.example"]).await;
    let url = server.url();
    let own = format!("http://{}", server.addr);
    for (origin, allowed) in [
        (own.as_str(), true),
        ("https://game.example", true),
        ("https://evil.example", false),
    ] {
        let headers = [("origin", origin)];
        if allowed {
            Client::open_with(&url, &headers, example("start.json")).await;
        } else {
            assert_eq!(Client::refused(&url, &headers).await.0, 403, "{origin}");
        }
        // A page served elsewhere (the demo with `?server=`) reads the model
        // through CORS, when its origin may open streams.
        let (status, response_headers, _) = http_get_with(server.addr, "/v1/model", &headers).await;
        assert_eq!(status, 200);
        let shared = response_headers
            .iter()
            .find(|(name, _)| name == "access-control-allow-origin")
            .map(|(_, value)| value.as_str());
        assert_eq!(shared, allowed.then_some(origin), "{origin}");
    }
    server.stop().await;
}

#[tokio::test]
async fn http_endpoints() {
    let server = server(&[]).await;
    assert_eq!(
        http_get(server.addr, "/healthz").await,
        (200, "ok\n".to_string())
    );
    assert_eq!(
        http_get(server.addr, "/readyz").await,
        (200, "ready\n".to_string())
    );
    let (status, body) = http_get(server.addr, "/v1/model").await;
    assert_eq!(status, 200);
    let model: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(model["name"], "default");
    assert_eq!(model["latency_frames"], 34);
    assert_eq!(model["latency_ms"], 1000.0 * 34.0 / 30.0);
    assert_eq!(model["window"], json!({"past": 30, "future": 30}));
    assert_eq!(
        model["smoothing"],
        json!({"window": 9, "order": 3, "lookahead": 4})
    );
    assert_eq!(model["skeleton"]["joints"].as_array().unwrap().len(), 83);
    let bundle: Value =
        serde_json::from_str(&std::fs::read_to_string("models/default/bundle.json").unwrap())
            .unwrap();
    for evaluation in ["validation", "real_speech"] {
        assert!(
            model["metrics"][evaluation].is_object(),
            "{evaluation} missing"
        );
    }
    assert_eq!(model["metrics"], bundle["metrics"]);
    let (status, page) = http_get(server.addr, "/").await;
    assert_eq!(status, 200);
    assert!(
        page.contains("js/app.js"),
        "the browser demo is served at /"
    );
    // Browsers refuse ES modules served without a JavaScript type.
    for module in [
        "/js/app.js",
        "/vendor/three/three.module.js",
        "/vendor/three/three.core.js",
    ] {
        let (status, headers, _) = http_get_with(server.addr, module, &[]).await;
        assert_eq!(status, 200, "{module}");
        let content_type = headers
            .iter()
            .find(|(name, _)| name == "content-type")
            .unwrap();
        assert!(
            content_type.1.contains("javascript"),
            "{module}: {}",
            content_type.1
        );
    }
    let metrics = server.metrics().await;
    // Every reason and every stage is a series from the start, at 0.
    for series in [
        "recell_sessions_rejected_total{reason=\"server_full\"} 0",
        "recell_sessions_rejected_total{reason=\"unauthorized\"} 0",
        "recell_sessions_failed_total{reason=\"bad_start\"} 0",
        "recell_sessions_failed_total{reason=\"internal\"} 0",
        "recell_frame_stage_seconds_count{stage=\"input_queue\"} 0",
        "recell_frame_stage_seconds_count{stage=\"write\"} 0",
    ] {
        assert!(metrics.contains(series), "{series} missing");
    }
    // The Grafana dashboard of deploy/ only plots what the server exports.
    let dashboard = std::fs::read_to_string("deploy/grafana/recell-dashboard.json").unwrap();
    let plotted: std::collections::BTreeSet<&str> = dashboard
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .filter(|word| word.starts_with("recell_"))
        .collect();
    assert!(plotted.len() >= 6, "{plotted:?}");
    for name in plotted {
        assert!(
            metrics.contains(&format!("\n{name}")),
            "the dashboard plots {name}, which /metrics lacks"
        );
    }
    for family in [
        "recell_sessions_active",
        "recell_step_batch_size",
        "recell_added_latency_seconds",
    ] {
        assert!(
            metrics.contains(&format!("# TYPE {family}")),
            "{family} missing:\n{metrics}"
        );
    }
    server.stop().await;
}

#[tokio::test]
async fn shutdown_finishes_open_sessions_and_refuses_new_ones() {
    let server = server(&["--grace-seconds", "30"]).await;
    let pcm = recell::audio::read_wav(Path::new("tests/data/speech/mary.wav")).unwrap();
    let mut clients = Vec::new();
    for _ in 0..3 {
        let (mut client, _) = Client::open(&server.url(), no_transcript()).await;
        client
            .send_audio(&wav_bytes("tests/data/speech/mary.wav"))
            .await;
        clients.push(client);
    }
    // A session's first pose means the server has read its audio.
    let mut first_poses = Vec::new();
    for client in &mut clients {
        first_poses.push(client.next().await);
    }
    let addr = server.addr;
    let url = server.url();
    let stopped = server.stop_in_background();
    let expected: Vec<String> = generate(&model(), &pcm, None, RotationFormat::EulerZxyDeg, None)
        .unwrap()
        .poses
        .iter()
        .map(|p| p.to_json())
        .collect();
    for (client, first) in clients.iter_mut().zip(first_poses) {
        let transcript = client.until_closed().await;
        let warning = transcript
            .messages
            .iter()
            .find(|m| m["type"] == "warning")
            .unwrap();
        assert_eq!(warning["code"], "going_away");
        let mut lines = vec![first.text()];
        lines.extend(transcript.pose_lines());
        assert_same_lines(&lines, &expected);
        assert!(transcript.end().is_some());
        assert_eq!(transcript.closed, Closed::Code(1001));
    }
    stopped.await.unwrap().unwrap();
    assert!(
        tokio::net::TcpStream::connect(addr).await.is_err(),
        "still listening at {url}"
    );
}

#[tokio::test]
async fn the_load_generator_accounts_for_every_frame_of_every_session() {
    let server = server(&[]).await;
    let pcm = recell::audio::read_wav(Path::new("tests/data/speech/bobby.wav")).unwrap();
    // JSON poses on the model's skeleton, then binary poses retargeted onto a
    // shipped rig (which this server offers by default).
    for (pose_format, target) in [
        (PoseFormat::Json, None),
        (PoseFormat::Binary, Some("unity-apose".to_string())),
    ] {
        let plan = LoadPlan {
            url: server.url(),
            api_key: None,
            sessions: 4,
            duration: Duration::from_secs(2),
            samples: Arc::new(
                pcm.samples
                    .iter()
                    .map(|s| (s * 32767.0).round() as i16)
                    .collect(),
            ),
            sample_rate: pcm.sample_rate,
            words: None,
            chunk: Duration::from_millis(20),
            pose_format,
            target,
            model: None,
        };
        let progress = Arc::new(recell::client::load::Progress::default());
        let report = recell::client::load::run(&plan, progress.clone()).await;
        let counted = |counter: &std::sync::atomic::AtomicU64| {
            counter.load(std::sync::atomic::Ordering::Relaxed)
        };
        assert_eq!(counted(&progress.frames), report.frames_received);
        assert_eq!(counted(&progress.live_frames), report.live_frames);
        assert_eq!(counted(&progress.late_frames), report.late_frames);
        assert!(
            report.errors.is_empty(),
            "{pose_format:?}: {:?}",
            report.errors
        );
        assert_eq!(report.completed, 4);
        // 2 s at 30 fps, each frame once; all but the tail timed.
        assert_eq!(report.frames_expected, 4 * 60);
        assert_eq!(report.frames_received, 4 * 60, "{pose_format:?}");
        assert_eq!(
            (
                report.frames_missing,
                report.frames_duplicated,
                report.frames_out_of_order
            ),
            (0, 0, 0)
        );
        assert_eq!(report.live_frames + report.tail_frames, 4 * 60);
        assert_eq!(report.tail_frames, 4 * 34);
        assert!(report.p50_ms <= report.p99_ms && report.p99_ms <= report.max_ms);
    }
    assert_eq!(server.metric("recell_frames_emitted_total").await, 480.0);
    server.stop().await;
}

/// `recell stream` run as a process against the server.
async fn recell_stream(args: Vec<String>) -> std::process::Output {
    tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_recell"))
            .arg("stream")
            .args(args)
            .output()
            .unwrap()
    })
    .await
    .unwrap()
}

#[tokio::test]
async fn recell_stream_writes_exactly_what_generate_writes() {
    let server = server(&[]).await;
    let out = tempfile::tempdir().unwrap();
    let path = |name: &str| out.path().join(name).display().to_string();
    let (wav, words) = (
        "tests/data/speech/mary.wav",
        "tests/data/speech/mary.TextGrid",
    );
    for target in ["generated.jsonl", "generated.bvh"] {
        let status = std::process::Command::new(env!("CARGO_BIN_EXE_recell"))
            .args([
                "generate",
                wav,
                "--words",
                words,
                "--rotation",
                "quat_xyzw",
                "-o",
                &path(target),
            ])
            .status()
            .unwrap();
        assert!(status.success());
    }
    for speed in ["realtime", "fastest"] {
        let output = recell_stream(
            [
                wav,
                "--words",
                words,
                "--url",
                &server.url(),
                "--send-speed",
                speed,
                "--rotation",
                "quat_xyzw",
            ]
            .into_iter()
            .map(String::from)
            .chain([
                "--jsonl".into(),
                path("streamed.jsonl"),
                "--bvh".into(),
                path("streamed.bvh"),
            ])
            .collect(),
        )
        .await;
        let said = String::from_utf8_lossy(&output.stderr).to_string();
        assert!(output.status.success(), "{said}");
        assert!(said.contains("56 frames"), "{said}");
        for (streamed, generated) in [
            ("streamed.jsonl", "generated.jsonl"),
            ("streamed.bvh", "generated.bvh"),
        ] {
            let streamed = std::fs::read(path(streamed)).unwrap();
            assert!(
                streamed == std::fs::read(path(generated)).unwrap(),
                "{speed}: {generated} differs"
            );
        }
    }
    server.stop().await;
}

#[tokio::test]
async fn recell_stream_reports_a_refused_session_cleanly() {
    let server = server(&["--max-sample-rate", "44100"]).await;
    let output = recell_stream(vec![
        "tests/data/speech/mary.wav".into(),
        "--url".into(),
        server.url(),
    ])
    .await;
    assert!(!output.status.success());
    let said = String::from_utf8(output.stderr).unwrap();
    assert!(
        said.contains("bad_start") && said.contains("48000 Hz"),
        "{said}"
    );
    server.stop().await;
}

/// Equal line lists; on failure says where they part, without printing
/// thousands of numbers.
fn assert_same_lines(actual: &[String], expected: &[String]) {
    let short = |line: Option<&String>| line.map(|l| l.chars().take(160).collect::<String>());
    if let Some(at) =
        (0..actual.len().max(expected.len())).find(|&i| actual.get(i) != expected.get(i))
    {
        panic!(
            "{} lines, {} expected; first difference at line {at}:\n  got      {:?}\n  expected {:?}",
            actual.len(),
            expected.len(),
            short(actual.get(at)),
            short(expected.get(at))
        );
    }
}
