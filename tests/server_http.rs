//! The server's HTTP side and its lifecycle, over real sockets on 127.0.0.1:
//! API keys (header or token), allowed origins, the health, readiness,
//! metrics and model endpoints, and shutdown that lets sessions finish.

mod client;

use std::path::Path;

use serde_json::{Value, json};

use client::{
    Client, Closed, assert_same_lines, example, http_get, http_get_with, no_transcript,
    offline_lines, server, wav_bytes,
};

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
    let expected = offline_lines(&pcm);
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
