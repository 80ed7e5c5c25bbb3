//! The server over real sockets on 127.0.0.1: full sessions equal offline
//! generation (JSON and binary poses, every rotation), many sessions at once,
//! the stages of a frame's latency, the load generator's accounting, and
//! `recell stream` against it. Bad input and limits: server_input.rs; HTTP,
//! keys, origins and shutdown: server_http.rs.

mod client;

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use serde_json::{Value, json};

use client::{
    Client, Closed, TestServer, assert_same_lines, generated_lines, no_transcript, offline_lines,
    server, wav_bytes,
};
use recell::client::load::LoadPlan;
use recell::server::protocol::PoseFormat;
use recell::text::read_transcript;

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
    let expected = offline_lines(&pcm);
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
