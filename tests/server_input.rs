//! The server's guard against bad clients, over real sockets on 127.0.0.1:
//! every documented bad input with its error and close code
//! (proto/examples/bad-inputs.json) beside a good session, the limits at
//! their edges, admission, idle and slow clients, pacing, disconnects.

mod client;

use std::time::Duration;

use serde_json::{Value, json};
use tokio::time::Instant;

use client::{
    Client, Closed, assert_same_lines, example, generated_lines, http_get, no_transcript, server,
    silence_s16, wav_bytes,
};
use recell::server::protocol::ErrorCode;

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
