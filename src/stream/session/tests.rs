//! Tests of one session: a pose for every frame, bad input refused by name, words
//! that arrive late, limits, and the latency the module documentation derives.

use super::*;
use crate::stream::Batcher;
use std::path::Path;
use std::sync::OnceLock;

fn model() -> Arc<Model> {
    static MODEL: OnceLock<Arc<Model>> = OnceLock::new();
    MODEL
        .get_or_init(|| Arc::new(Model::load(Path::new("models/default"), &[1]).unwrap()))
        .clone()
}

fn session(transcript: bool) -> Session {
    Session::new(model(), SessionOptions::new(16000, transcript)).unwrap()
}

/// Runs a session to its end; returns its poses and warning codes.
fn run(mut session: Session, samples: &[f32]) -> (Vec<Pose>, Vec<WarningCode>) {
    session.push_audio(samples).unwrap();
    session.finish().unwrap();
    let mut inference = model().inference().unwrap();
    Batcher::default()
        .run_until_idle(&mut [&mut session], &mut inference)
        .unwrap();
    assert!(session.is_complete());
    let warnings = session.take_warnings().map(|w| w.code).collect();
    (session.take_poses().collect(), warnings)
}

fn tone(seconds: f32, amplitude: f32) -> Vec<f32> {
    (0..(16000.0 * seconds) as usize)
        .map(|i| amplitude * (i as f32 * 0.07).sin())
        .collect()
}

fn all_finite(poses: &[Pose]) -> bool {
    poses
        .iter()
        .all(|p| p.rotations.iter().chain(&p.root).all(|v| v.is_finite()))
}

#[test]
fn every_step_the_input_makes_due_is_counted_until_it_runs() {
    let mut session = session(false);
    assert_eq!(session.due_steps(), 0);
    session.push_audio(&tone(2.0, 0.3)).unwrap();
    let reach = model().bundle.step_reach();
    assert!(session.frames > reach + 1);
    assert_eq!(session.due_steps(), session.frames - reach);
    let mut inference = model().inference().unwrap();
    let stepped = Batcher::default()
        .tick(&mut [&mut session], &mut inference)
        .unwrap();
    assert_eq!(stepped, 1);
    assert_eq!(session.due_steps(), session.frames - reach - 1);
    session.finish().unwrap();
    assert_eq!(session.due_steps(), session.total_steps().unwrap() - 1);
}

#[test]
fn every_frame_of_the_audio_gets_a_pose() {
    let (poses, warnings) = run(session(false), &tone(1.0, 0.3));
    assert_eq!(poses.len(), 30);
    assert!(poses.iter().enumerate().all(|(i, p)| p.frame == i as u64));
    assert!(warnings.is_empty(), "{warnings:?}");
}

#[test]
fn silence_and_clipping_give_finite_poses() {
    let (silent, _) = run(session(false), &vec![0.0; 16000]);
    let (clipped, _) = run(session(false), &tone(1.0, 40.0));
    assert!(all_finite(&silent) && all_finite(&clipped));
    assert_ne!(silent, clipped);
}

#[test]
fn non_finite_samples_are_silence_with_one_warning() {
    let mut samples = tone(1.0, 0.3);
    samples[100] = f32::NAN;
    samples[9000] = f32::INFINITY;
    let mut cleaned = samples.clone();
    cleaned[100] = 0.0;
    cleaned[9000] = 0.0;
    let (poses, warnings) = run(session(false), &samples);
    assert_eq!(warnings, [WarningCode::NonFiniteAudio]);
    assert_eq!(poses, run(session(false), &cleaned).0);
}

#[test]
fn too_short_audio_gives_no_pose_and_says_so() {
    let (poses, warnings) = run(session(false), &vec![0.1; 1000]);
    assert!(poses.is_empty());
    assert_eq!(warnings, [WarningCode::TooShort]);
}

fn word(word: &str, start: f64, end: f64) -> WordSpan {
    WordSpan {
        word: word.into(),
        start,
        end,
    }
}

#[test]
fn bad_words_are_refused_by_index_and_the_session_goes_on() {
    let mut s = session(true);
    for (bad, needle) in [
        (word("a", -0.5, 0.2), "negative"),
        (word("a", 0.5, 0.2), "before start"),
        (word("a", f64::NAN, 0.2), "finite"),
        (
            word(&"x".repeat(101), 0.0, 0.5),
            "101 characters, more than the limit of 100",
        ),
    ] {
        let error = s.add_words(&[word("ok", 0.0, 0.1), bad]).unwrap_err();
        assert!(
            matches!(error, SessionError::BadWord { index: 1, .. }),
            "{error}"
        );
        assert!(error.to_string().contains(needle), "{error}");
    }
    // The longest word allowed is accepted, and the stream still runs.
    s.add_words(&[word(&"x".repeat(100), 0.0, 0.5)]).unwrap();
    assert_eq!(run(s, &tone(0.5, 0.3)).0.len(), 15);
}

#[test]
fn documented_word_behaviours() {
    let mut s = session(true);
    s.add_words(&[
        word("", 0.1, 0.2),      // empty: covers nothing
        word("hello", 0.0, 0.4), // overlapping: the later start wins
        word("there", 0.2, 0.5),
        word("naïve", 0.3, 0.45),  // ï is not in the vocabulary: UNK
        word("later", 50.0, 51.0), // far beyond the audio
    ])
    .unwrap();
    let (poses, warnings) = run(s, &tone(0.5, 0.3));
    assert_eq!(poses.len(), 15);
    assert_eq!(
        warnings,
        [
            WarningCode::UnknownCharacters,
            WarningCode::WordsBeyondAudio
        ]
    );
}

#[test]
fn words_after_their_frames_were_computed_are_late() {
    let mut s = session(true);
    s.push_audio(&tone(1.5, 0.3)).unwrap();
    let mut inference = model().inference().unwrap();
    Batcher::default()
        .run_until_idle(&mut [&mut s], &mut inference)
        .unwrap();
    s.add_words(&[word("early", 0.1, 0.3)]).unwrap();
    assert_eq!(
        s.take_warnings().next().unwrap().code,
        WarningCode::LateWords
    );
}

#[test]
fn limits_and_protocol_errors() {
    let mut options = SessionOptions::new(16000, true);
    options.limits.max_pending_words = 2;
    let mut s = Session::new(model(), options).unwrap();
    s.add_words(&[word("a", 1.0, 1.1), word("b", 1.2, 1.3)])
        .unwrap();
    assert_eq!(
        s.add_words(&[word("c", 1.4, 1.5)]),
        Err(SessionError::TooManyWords { limit: 2 })
    );
    let mut silent = session(false);
    assert_eq!(
        silent.add_words(&[word("a", 0.0, 0.1)]),
        Err(SessionError::WordsWithoutTranscript)
    );
    silent.finish().unwrap();
    assert_eq!(silent.push_audio(&[0.0]), Err(SessionError::AfterEnd));
    assert_eq!(silent.finish(), Err(SessionError::AfterEnd));
    assert!(Session::new(model(), SessionOptions::new(0, false)).is_err());
}

#[test]
fn latency_is_the_future_window_and_the_smoothing_reach() {
    assert_eq!(session(false).latency_frames(), 30 + 4);
}
