//! The engine's threads run many sessions as batches; each session's events
//! equal offline generation of its input, whoever joins or leaves meanwhile.

use std::path::Path;
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use recell::audio::{Pcm, read_wav};
use recell::engine::{BatchPolicy, Engine, EngineOptions, Event, SessionFailure, TickObserver};
use recell::model::Model;
use recell::stream::{Pose, RotationFormat, SessionError, SessionOptions, generate};

fn model() -> Arc<Model> {
    Arc::new(Model::load(Path::new("models/default"), &[1, 2, 4, 8]).unwrap())
}

fn recording(rate: u32) -> Pcm {
    let mary = read_wav(Path::new("tests/data/speech/mary.wav")).unwrap();
    Pcm {
        sample_rate: rate,
        samples: mary.samples,
    }
}

/// Poses until `End`; panics on anything else.
fn collect(events: &Receiver<Event>) -> Vec<Pose> {
    let mut poses = Vec::new();
    loop {
        match events.recv().unwrap() {
            Event::Pose(pose, _) => poses.push(pose),
            Event::Warning(w) => panic!("unexpected warning {w:?}"),
            Event::End(summary) => {
                assert_eq!(summary.frames, poses.len() as u64);
                return poses;
            }
            Event::Failed(f) => panic!("session failed: {f}"),
        }
    }
}

#[test]
fn sessions_joining_and_leaving_do_not_disturb_each_other() {
    let model = model();
    let engine = Engine::start(model.clone(), 1).unwrap();
    let rates = [48000, 16000, 44100, 24000, 22050, 8000];
    let inputs: Vec<Pcm> = rates.into_iter().map(recording).collect();
    let mut running = Vec::new();
    // Each session opens after the previous one has sent some audio; one
    // extra session is dropped half-way, and one ends with bad input.
    let (quitter_sink, quitter_events) = mpsc::channel();
    let quitter = engine
        .open(SessionOptions::new(48000, false), quitter_sink)
        .unwrap();
    let (bad_sink, bad_events) = mpsc::channel();
    let bad = engine
        .open(SessionOptions::new(16000, false), bad_sink)
        .unwrap();
    for (index, pcm) in inputs.iter().enumerate() {
        let (sink, events) = mpsc::channel();
        let handle = engine
            .open(SessionOptions::new(pcm.sample_rate, false), sink)
            .unwrap();
        running.push((index, handle, events, 0usize));
        for (input, handle, _, sent) in &mut running {
            let chunk = 700 + 300 * index;
            let samples = &inputs[*input].samples;
            let end = (*sent + chunk * 20).min(samples.len());
            for piece in samples[*sent..end].chunks(chunk) {
                handle.push_audio(piece.to_vec());
            }
            *sent = end;
        }
        if index == 2 {
            quitter.push_audio(inputs[0].samples[..20000].to_vec());
            bad.add_words(vec![]);
        }
    }
    drop(quitter);
    bad.add_words(vec![recell::text::WordSpan {
        word: "no".into(),
        start: 0.0,
        end: 0.1,
    }]);
    for (input, handle, _, sent) in &mut running {
        let samples = &inputs[*input].samples;
        handle.push_audio(samples[*sent..].to_vec());
        handle.finish();
    }
    for (input, handle, events, _) in &running {
        let pcm = &inputs[*input];
        let alone = generate(&model, pcm, None, RotationFormat::default(), None).unwrap();
        let poses = collect(events);
        assert_eq!(poses.len(), alone.poses.len());
        assert!(
            poses == alone.poses,
            "session {} differs from offline",
            handle.id()
        );
    }
    // The dropped session's events stop; the bad one failed with its reason.
    assert!(
        quitter_events
            .iter()
            .all(|e| matches!(e, Event::Pose(..) | Event::Warning(_)))
    );
    match bad_events.recv().unwrap() {
        Event::Failed(SessionFailure::Input(SessionError::WordsWithoutTranscript)) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_session_ended_before_any_frame_still_gets_its_end() {
    let engine = Engine::start(model(), 1).unwrap();
    let (sink, events) = mpsc::channel();
    let session = engine
        .open(SessionOptions::new(16000, false), sink)
        .unwrap();
    session.push_audio(vec![0.0; 100]);
    session.finish();
    match events.recv_timeout(Duration::from_secs(30)).unwrap() {
        Event::Warning(warning) => assert_eq!(warning.code.name(), "too_short"),
        other => panic!("expected the too_short warning, got {other:?}"),
    }
    match events.recv_timeout(Duration::from_secs(30)).unwrap() {
        Event::End(summary) => assert_eq!(summary.frames, 0),
        other => panic!("expected the end, got {other:?}"),
    }
}

/// The size of every tick.
#[derive(Default)]
struct TickSizes(Mutex<Vec<usize>>);

impl TickObserver for TickSizes {
    fn tick(&self, steps: usize, _duration: Duration) {
        self.0.lock().unwrap().push(steps);
    }
}

#[test]
fn a_tick_steps_at_most_max_batch_sessions_and_each_still_equals_offline() {
    let model = model();
    let mary = recording(24000);
    // Five different inputs, each given whole at once: all their steps are
    // due together, more than a tick may take.
    let inputs: Vec<Pcm> = (0..5)
        .map(|k| Pcm {
            sample_rate: 24000,
            samples: mary.samples[k * 7000..k * 7000 + 48000].to_vec(),
        })
        .collect();
    let offline: Vec<Vec<Pose>> = inputs
        .iter()
        .map(|pcm| {
            generate(&model, pcm, None, RotationFormat::default(), None)
                .unwrap()
                .poses
        })
        .collect();
    for max_batch in [1, 3] {
        let sizes = Arc::new(TickSizes::default());
        let options = EngineOptions {
            threads: 1,
            batching: BatchPolicy {
                max_batch,
                window: Duration::from_millis(20),
            },
            observer: sizes.clone(),
        };
        let engine = Engine::with_options(model.clone(), options).unwrap();
        let sessions: Vec<_> = inputs
            .iter()
            .map(|pcm| {
                let (sink, events) = mpsc::channel();
                let handle = engine
                    .open(SessionOptions::new(pcm.sample_rate, false), sink)
                    .unwrap();
                handle.push_audio(pcm.samples.clone());
                handle.finish();
                (handle, events)
            })
            .collect();
        for ((_, events), alone) in sessions.iter().zip(&offline) {
            assert!(collect(events) == *alone, "max batch {max_batch}");
        }
        let sizes = sizes.0.lock().unwrap();
        assert!(sizes.iter().all(|&n| n <= max_batch), "{sizes:?}");
        assert!(sizes.iter().filter(|&&n| n == max_batch).count() > 10);
    }
}
