//! `recell stream --mic` against a PulseAudio virtual microphone: a null
//! sink whose monitor is the input device, fed with a speech WAV in real time
//! by `sox | pacat` (../shared/notes/testing-recipes.md). The audio the
//! client captured matches the WAV in rate and level, the poses it received
//! are exactly what `recell generate` makes of that audio, Ctrl-C ends the
//! stream cleanly, and a bad device or a refused session is a clear error.
//! Needs `pulseaudio`, `pulseaudio-utils` and `sox` (scripts/setup-system)
//! and the cargo feature `mic` (scripts/test turns it on).
#![cfg(feature = "mic")]

mod client;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use client::{TestServer, generated_lines, read_lines};
use recell::audio::{StreamResampler, read_wav};
use recell::model::{Bundle, Model};
use recell::server::ServerConfig;

const SPEECH: &str = "tests/data/speech/mary.wav";
const DEVICE: &str = "pulseaudio:vmic.monitor";
/// Everything a test waits for comes well within this.
const PATIENCE: Duration = Duration::from_secs(60);

/// One virtual microphone at a time: each plays and captures audio in real
/// time, and four at once (a daemon, a feed, a client and a server each)
/// on a 2-core machine starved the feed enough to drop audio (a capture
/// that drifted by 27 ms against its WAV, in CI).
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// A PulseAudio daemon of its own (runtime folder in a temp dir) with a
/// null sink `vmic` at 48 kHz mono whose monitor is the default source.
struct VirtualMic {
    dir: tempfile::TempDir,
    daemon: Child,
    /// Held until the daemon is gone (fields drop after `drop`).
    _turn: MutexGuard<'static, ()>,
}

impl VirtualMic {
    fn start() -> VirtualMic {
        // A test that failed while holding the lock leaves nothing behind.
        let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        let dir = tempfile::tempdir().unwrap();
        let daemon = Command::new("pulseaudio")
            .args([
                "-n",
                "--daemonize=no",
                "--exit-idle-time=-1",
                "-L",
                "module-native-protocol-unix",
                "-L",
                "module-null-sink sink_name=vmic rate=48000 channels=1",
                "-L",
                "module-always-sink",
            ])
            .envs(pulse_env(dir.path()))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("running pulseaudio (scripts/setup-system installs it)");
        let mic = VirtualMic {
            dir,
            daemon,
            _turn: turn,
        };
        let deadline = Instant::now() + PATIENCE;
        while !mic.pactl(&["info"]) {
            assert!(Instant::now() < deadline, "pulseaudio did not come up");
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(mic.pactl(&["set-default-source", "vmic.monitor"]));
        mic
    }

    fn env(&self) -> [(&'static str, PathBuf); 2] {
        pulse_env(self.dir.path())
    }

    fn pactl(&self, args: &[&str]) -> bool {
        Command::new("pactl")
            .args(args)
            .envs(self.env())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|status| status.success())
    }

    /// Plays a WAV into the sink in real time (16-bit, 48 kHz, mono, as
    /// the sink takes it), then 3 s of silence; returns the two processes
    /// of the pipe.
    fn play(&self, wav: &str) -> [Child; 2] {
        let mut sox = Command::new("sox")
            .args(["-q", wav, "-t", "raw", "-e", "signed", "-b", "16"])
            .args(["-c", "1", "-r", "48000", "-"])
            // The silence keeps the sink busy until the capture ends: a null
            // sink left without a stream renders in bursts of about 0.7 s,
            // which its monitor hands over seconds late, all at once.
            .args(["pad", "0", "3"])
            .stdout(Stdio::piped())
            .spawn()
            .expect("running sox");
        let pacat = Command::new("pacat")
            .args(["--playback", "--device=vmic", "--format=s16le"])
            // A buffer of 200 ms: a feed starved for longer than its buffer
            // leaves a gap in what the microphone hears, which the drift
            // check would blame on the capture.
            .args(["--rate=48000", "--channels=1", "--latency-msec=200"])
            .envs(self.env())
            .stdin(sox.stdout.take().unwrap())
            .spawn()
            .expect("running pacat");
        [sox, pacat]
    }
}

impl Drop for VirtualMic {
    fn drop(&mut self) {
        let _ = self.daemon.kill();
        let _ = self.daemon.wait();
    }
}

fn pulse_env(dir: &Path) -> [(&'static str, PathBuf); 2] {
    [("XDG_RUNTIME_DIR", dir.into()), ("HOME", dir.into())]
}

/// `recell stream --mic` running, its stderr read line by line.
struct MicStream {
    child: Child,
    lines: Receiver<String>,
    said: Vec<String>,
}

impl MicStream {
    fn start<S: AsRef<std::ffi::OsStr>>(
        mic: &VirtualMic,
        args: impl IntoIterator<Item = S>,
    ) -> MicStream {
        let mut child = Command::new(env!("CARGO_BIN_EXE_recell"))
            .args(["stream", "--mic"])
            .args(args)
            .envs(mic.env())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        let (lines_out, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = lines_out.send(line);
            }
        });
        MicStream {
            child,
            lines,
            said: Vec::new(),
        }
    }

    /// Waits for a line of stderr that contains `text`.
    fn wait_for(&mut self, text: &str) {
        let deadline = Instant::now() + PATIENCE;
        loop {
            match self.lines.recv_timeout(deadline - Instant::now()) {
                Ok(line) => {
                    let found = line.contains(text);
                    self.said.push(line);
                    if found {
                        return;
                    }
                }
                Err(RecvTimeoutError::Timeout) => self.fail(&format!("no line with {text:?}")),
                Err(RecvTimeoutError::Disconnected) => {
                    self.fail(&format!("exited before saying {text:?}"))
                }
            }
        }
    }

    fn interrupt(&self) {
        let pid = self.child.id().to_string();
        assert!(
            Command::new("kill")
                .args(["-INT", &pid])
                .status()
                .unwrap()
                .success()
        );
    }

    /// Waits for the exit; returns whether it succeeded and all it said.
    fn finish(mut self) -> (bool, String) {
        // stderr closes when the process exits.
        let deadline = Instant::now() + PATIENCE;
        loop {
            match self.lines.recv_timeout(deadline - Instant::now()) {
                Ok(line) => self.said.push(line),
                Err(RecvTimeoutError::Timeout) => self.fail("did not exit"),
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        let status = self.child.wait().unwrap();
        (status.success(), self.said.join("\n"))
    }

    fn fail(&mut self, why: &str) -> ! {
        let _ = self.child.kill();
        panic!(
            "recell stream --mic {why}; it said:\n{}",
            self.said.join("\n")
        );
    }
}

fn wait_all(children: [Child; 2]) {
    for mut child in children {
        assert!(child.wait().unwrap().success());
    }
}

async fn server(flags: &[&str]) -> TestServer {
    let model = Arc::new(Model::load(Path::new("models/default"), &[1]).unwrap());
    TestServer::start(ServerConfig::from_flags(flags).unwrap(), model).await
}

/// Runs blocking process work beside the server's async tasks.
async fn blocking<T: Send + 'static>(work: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::task::spawn_blocking(work).await.unwrap()
}

/// Where a test has `recell stream --mic` write the audio sent and the poses.
struct Outputs {
    _dir: tempfile::TempDir,
    recorded: PathBuf,
    jsonl: PathBuf,
}

impl Outputs {
    fn new() -> Outputs {
        let dir = tempfile::tempdir().unwrap();
        Outputs {
            recorded: dir.path().join("mic.wav"),
            jsonl: dir.path().join("poses.jsonl"),
            _dir: dir,
        }
    }

    /// The flags of a stream to `url` that writes both.
    fn flags(&self, url: String) -> Vec<String> {
        let path = |p: &Path| p.display().to_string();
        vec![
            "--url".into(),
            url,
            "--record".into(),
            path(&self.recorded),
            "--jsonl".into(),
            path(&self.jsonl),
        ]
    }
}

/// The JSON lines streamed equal what `recell generate` makes of the audio
/// recorded, which is exactly the audio sent.
fn assert_poses_are_those_of(jsonl: &Path, recorded: &Path) {
    let streamed = read_lines(jsonl);
    let generated = generated_lines(recorded.to_str().unwrap(), None, "euler_zxy_deg");
    assert!(!streamed.is_empty());
    assert!(
        streamed == generated,
        "{} poses streamed, {} generated from the recording; they differ",
        streamed.len(),
        generated.len()
    );
}

/// The p50 of "from a sound at the microphone to its pose here: p50 X ms".
fn heard_p50_ms(said: &str) -> f64 {
    let line = said
        .lines()
        .find_map(|line| line.strip_prefix("from a sound at the microphone to its pose here: p50 "))
        .unwrap_or_else(|| panic!("no end-to-end latency in:\n{said}"));
    line.split(' ').next().unwrap().parse().unwrap()
}

#[tokio::test]
async fn the_microphone_captures_the_speech_at_its_rate_and_level_and_gets_its_poses() {
    let server = server(&[]).await;
    let outputs = Outputs::new();
    let flags = outputs.flags(server.url());
    let said = blocking(move || {
        let mic = VirtualMic::start();
        let device = ["--device", DEVICE, "--duration", "4"].map(String::from);
        let mut stream = MicStream::start(&mic, device.into_iter().chain(flags));
        stream.wait_for("microphone pulseaudio:vmic.monitor (1 ch, 48000 Hz");
        stream.wait_for("capturing from pulseaudio:vmic.monitor");
        wait_all(mic.play(SPEECH));
        let (succeeded, said) = stream.finish();
        assert!(succeeded, "{said}");
        said
    })
    .await;
    assert!(said.contains("captured 4.00 s"), "{said}");
    assert!(said.contains("120 frames"), "{said}");
    // A pose leaves the server a model latency after its frame's audio,
    // so it reaches the client at least that long after the sound; the
    // capture, the 20 ms chunks and the server add a little more.
    let heard = heard_p50_ms(&said);
    let bundle = Bundle::load(Path::new("models/default")).unwrap();
    let model = bundle.latency_ms();
    assert!(
        (model..model + 500.0).contains(&heard),
        "a sound's pose came {heard} ms after it; the model's latency is {model} ms\n{said}"
    );

    let captured = read_wav(&outputs.recorded).unwrap();
    assert_eq!(captured.sample_rate, 24000);
    assert_eq!(captured.samples.len(), 4 * 24000);
    let speech = read_wav(Path::new(SPEECH)).unwrap();
    let reference = resample(&speech.samples, speech.sample_rate, 24000);
    let comparison = compare(&captured.samples, &reference);
    eprintln!("capture against the WAV: {comparison:?}");
    // The same samples through the sink: no drift between the first and
    // the last half second of speech, the same level, the same waveform.
    assert!(
        comparison.drift_samples.abs() < 0.25,
        "drift {comparison:?}"
    );
    assert!(comparison.level_db.abs() < 0.1, "level {comparison:?}");
    assert!(comparison.correlation > 0.99, "waveform {comparison:?}");
    assert_poses_are_those_of(&outputs.jsonl, &outputs.recorded);
    server.stop().await;
}

#[tokio::test]
async fn ctrl_c_ends_a_microphone_stream_with_the_poses_of_all_it_sent() {
    let server = server(&[]).await;
    let outputs = Outputs::new();
    let flags = outputs.flags(server.url());
    let said = blocking(move || {
        let mic = VirtualMic::start();
        // The default device: the monitor set as default source.
        let mut stream = MicStream::start(&mic, flags);
        stream.wait_for("capturing from pulseaudio:vmic.monitor");
        let feed = mic.play(SPEECH);
        // A status line: poses are coming back.
        stream.wait_for(" frames, added latency");
        stream.interrupt();
        let (succeeded, said) = stream.finish();
        wait_all(feed);
        assert!(succeeded, "{said}");
        said
    })
    .await;
    assert!(said.contains("stopping"), "{said}");
    let captured = read_wav(&outputs.recorded).unwrap();
    let frames = captured.samples.len() as u64 * 30 / 24000;
    assert!(said.contains(&format!(" {frames} frames, ")), "{said}");
    assert_poses_are_those_of(&outputs.jsonl, &outputs.recorded);
    server.stop().await;
}

#[tokio::test]
async fn a_refused_microphone_session_is_a_clear_error_and_stops_the_capture() {
    // The server refuses 24 kHz, the rate the client sends.
    let server = server(&["--max-sample-rate", "16000"]).await;
    let url = server.url();
    let said = blocking(move || {
        let mic = VirtualMic::start();
        let (succeeded, said) =
            MicStream::start(&mic, ["--device", "Monitor of Null Output", "--url", &url]).finish();
        assert!(!succeeded, "{said}");
        said
    })
    .await;
    // The device named by its description, not its id, was found; the
    // capture never began.
    assert!(
        said.contains("microphone pulseaudio:vmic.monitor"),
        "{said}"
    );
    assert!(!said.contains("capturing from"), "{said}");
    assert!(
        said.contains("bad_start") && said.contains("24000 Hz"),
        "{said}"
    );
    server.stop().await;
}

#[test]
fn devices_are_listed_and_an_unknown_one_is_named_in_the_error() {
    let mic = VirtualMic::start();
    let listed = Command::new(env!("CARGO_BIN_EXE_recell"))
        .args(["stream", "--list-devices"])
        .envs(mic.env())
        .output()
        .unwrap();
    assert!(listed.status.success());
    let listed = String::from_utf8(listed.stdout).unwrap();
    assert!(
        listed.contains(
            "pulseaudio:vmic.monitor (default)\n    Monitor of Null Output; 1 ch, 48000 Hz, i16"
        ),
        "{listed}"
    );
    let (succeeded, said) = MicStream::start(&mic, ["--device", "no-such-mic"]).finish();
    assert!(!succeeded);
    assert!(
        said.contains("no input device \"no-such-mic\"") && said.contains(DEVICE),
        "{said}"
    );
}

fn resample(samples: &[f32], from: u32, to: u32) -> Vec<f32> {
    let mut resampler = StreamResampler::new(from, to).unwrap();
    let mut out = Vec::new();
    resampler.push(samples, &mut out);
    resampler.finish(&mut out);
    out
}

/// How a capture compares with the reference it should contain.
#[derive(Debug)]
struct Comparison {
    /// Lag at the last half second minus lag at the first: non-zero when the
    /// capture runs at another rate or lost or gained samples.
    drift_samples: f64,
    /// RMS of the capture over the reference's span against the reference's.
    level_db: f64,
    /// Normalised correlation there.
    correlation: f64,
}

fn compare(capture: &[f32], reference: &[f32]) -> Comparison {
    let half_second = 12000;
    let lag = locate(capture, reference, 0);
    let first = locate(capture, &reference[..half_second], 0);
    let last_start = reference.len() - half_second;
    let last = locate(capture, &reference[last_start..], last_start);
    let span = &capture[lag.round() as usize..][..reference.len()];
    let rms =
        |x: &[f32]| (x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
    Comparison {
        drift_samples: last - first,
        level_db: 20.0 * (rms(span) / rms(reference)).log10(),
        correlation: correlation(span, reference),
    }
}

/// Where `part` (which starts `offset` samples into the reference) lies in
/// the capture, as the reference's start, to a fraction of a sample: a
/// coarse search on 10 ms energy envelopes, then the best sample lag near
/// it, refined by a parabola through its neighbours.
fn locate(capture: &[f32], part: &[f32], offset: usize) -> f64 {
    const HOP: usize = 240;
    let envelope = |x: &[f32]| -> Vec<f32> {
        x.chunks_exact(HOP)
            .map(|c| c.iter().map(|v| v * v).sum::<f32>().sqrt())
            .collect()
    };
    let (capture_envelope, part_envelope) = (envelope(capture), envelope(part));
    let coarse = (0..=capture_envelope.len() - part_envelope.len())
        .max_by(|&a, &b| {
            let score = |lag: usize| correlation(&capture_envelope[lag..], &part_envelope);
            score(a).total_cmp(&score(b))
        })
        .unwrap()
        * HOP;
    let score = |lag: usize| -> f64 {
        capture[lag..][..part.len()]
            .iter()
            .zip(part)
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum()
    };
    let lags = coarse.saturating_sub(2 * HOP)..(coarse + 2 * HOP).min(capture.len() - part.len());
    let best = lags
        .clone()
        .max_by(|&a, &b| score(a).total_cmp(&score(b)))
        .unwrap();
    assert!(
        best > lags.start && best + 1 < lags.end,
        "no peak near the envelope's"
    );
    let (before, at, after) = (score(best - 1), score(best), score(best + 1));
    let vertex = 0.5 * (before - after) / (before - 2.0 * at + after);
    best as f64 + vertex - offset as f64
}

/// Normalised correlation of `b` with the start of `a`.
fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x as f64, y as f64);
        (ab, aa, bb) = (ab + x * y, aa + x * x, bb + y * y);
    }
    ab / (aa * bb).sqrt().max(f64::MIN_POSITIVE)
}
