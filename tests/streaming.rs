//! Streaming equals offline, for every window size shipped (the default
//! model's 30 future frames and the low-latency model's few): a session fed
//! in random chunks, at several sample rates, with its words arriving in
//! random order, and sessions batched together (joining and leaving at
//! different times), each give exactly the poses of offline generation of
//! the same input; and each pose leaves exactly when the audio its latency
//! names is in, not one sample earlier.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use proptest::prelude::*;
use recell::audio::{Pcm, read_wav};
use recell::model::Model;
use recell::stream::{Batcher, Pose, RotationFormat, Session, SessionOptions, generate};
use recell::text::{WordSpan, read_transcript};

/// The shipped bundles, whose windows differ.
const BUNDLES: [&str; 2] = ["models/default", "models/low-latency"];

fn model(bundle: &str) -> Arc<Model> {
    static MODELS: OnceLock<Vec<Arc<Model>>> = OnceLock::new();
    let models = MODELS.get_or_init(|| {
        BUNDLES
            .iter()
            .map(|dir| Arc::new(Model::load(Path::new(dir), &[1, 2, 4, 8]).unwrap()))
            .collect()
    });
    let index = BUNDLES.iter().position(|b| *b == bundle).unwrap();
    models[index].clone()
}

fn mary() -> &'static (Pcm, Vec<WordSpan>) {
    static MARY: OnceLock<(Pcm, Vec<WordSpan>)> = OnceLock::new();
    MARY.get_or_init(|| {
        (
            read_wav(Path::new("tests/data/speech/mary.wav")).unwrap(),
            read_transcript(Path::new("tests/data/speech/mary.TextGrid")).unwrap(),
        )
    })
}

/// The recording declared at `rate` (the same samples, another clock).
fn at_rate(rate: u32) -> (Pcm, Vec<WordSpan>) {
    let (pcm, words) = mary();
    let scale = pcm.sample_rate as f64 / rate as f64;
    let words = words
        .iter()
        .map(|w| WordSpan {
            word: w.word.clone(),
            start: w.start * scale,
            end: w.end * scale,
        })
        .collect();
    let pcm = Pcm {
        sample_rate: rate,
        samples: pcm.samples.clone(),
    };
    (pcm, words)
}

fn offline(model: &Arc<Model>, pcm: &Pcm, words: &[WordSpan]) -> Vec<Pose> {
    generate(model, pcm, Some(words), RotationFormat::QuatXyzw, None)
        .unwrap()
        .poses
}

/// A live stream: chunks of audio, each word sent before the audio reaches
/// its start, work run after every message (as the engine does).
struct Feed<'a> {
    model: Arc<Model>,
    pcm: &'a Pcm,
    words: Vec<WordSpan>,
    chunks: Vec<usize>,
}

impl Feed<'_> {
    fn session(&self) -> Session {
        let mut options = SessionOptions::new(self.pcm.sample_rate, true);
        options.rotation = RotationFormat::QuatXyzw;
        Session::new(self.model.clone(), options).unwrap()
    }

    /// Sends the next message; false once the stream has ended.
    fn send(&self, session: &mut Session, sent: &mut usize, words_sent: &mut usize) -> bool {
        let samples = &self.pcm.samples;
        if *sent == samples.len() {
            if *words_sent < self.words.len() {
                session.add_words(&self.words[*words_sent..]).unwrap();
                *words_sent = self.words.len();
            }
            if session.finish().is_ok() {
                return true;
            }
            return false;
        }
        let size = self.chunks[*sent % self.chunks.len()];
        let end = (*sent + size).min(samples.len());
        let reached = end as f64 / self.pcm.sample_rate as f64;
        // Words are sent in their shuffled order, but no later than the audio
        // reaches their start.
        let due = self.words[*words_sent..]
            .iter()
            .position(|w| w.start <= reached + 0.05);
        if let Some(position) = due {
            let batch = *words_sent..*words_sent + position + 1;
            session.add_words(&self.words[batch.clone()]).unwrap();
            *words_sent = batch.end;
            return true;
        }
        session.push_audio(&samples[*sent..end]).unwrap();
        *sent = end;
        true
    }
}

fn streamed(feed: &Feed) -> Vec<Pose> {
    let mut session = feed.session();
    let mut inference = feed.model.inference().unwrap();
    let mut batcher = Batcher::default();
    let (mut sent, mut words_sent) = (0, 0);
    let mut poses = Vec::new();
    while feed.send(&mut session, &mut sent, &mut words_sent) {
        batcher
            .run_until_idle(&mut [&mut session], &mut inference)
            .unwrap();
        poses.extend(session.take_poses());
    }
    assert!(session.is_complete());
    poses
}

/// The words in the order of `keys`: arrival order is random, except that
/// `Feed` sends a word early when the audio is about to reach it.
fn shuffled(words: &[WordSpan], keys: &[u32]) -> Vec<WordSpan> {
    let mut order: Vec<(u32, &WordSpan)> = keys.iter().copied().zip(words).collect();
    order.sort_by_key(|(k, _)| *k);
    order.into_iter().map(|(_, w)| w.clone()).collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(10))]
    #[test]
    fn streaming_in_any_chunks_equals_offline(
        bundle in prop::sample::select(BUNDLES.to_vec()),
        rate in prop::sample::select(vec![16000u32, 22050, 44100, 48000]),
        chunks in prop::collection::vec(1usize..6000, 1..20),
        keys in prop::collection::vec(any::<u32>(), 64),
    ) {
        let (pcm, words) = at_rate(rate);
        let model = model(bundle);
        let expected = offline(&model, &pcm, &words);
        let feed = Feed { model, pcm: &pcm, words: shuffled(&words, &keys), chunks };
        let poses = streamed(&feed);
        prop_assert_eq!(poses.len(), expected.len());
        prop_assert!(poses == expected, "streamed poses differ from offline");
    }
}

#[test]
fn sessions_batched_together_equal_each_alone() {
    for bundle in BUNDLES {
        batched_sessions_equal_each_alone(&model(bundle));
    }
}

fn batched_sessions_equal_each_alone(model: &Arc<Model>) {
    let inputs: Vec<(Pcm, Vec<WordSpan>)> = [48000, 16000, 44100, 24000, 22050]
        .into_iter()
        .map(at_rate)
        .collect();
    let feeds: Vec<Feed> = inputs
        .iter()
        .enumerate()
        .map(|(i, (pcm, words))| Feed {
            model: model.clone(),
            pcm,
            words: words.clone(),
            chunks: vec![480 + 397 * i, 1200, 7 + i],
        })
        .collect();
    // Session i joins after i * 10 messages; all run through one batcher,
    // leaving as each finishes.
    let mut inference = model.inference().unwrap();
    let mut batcher = Batcher::default();
    let mut live: Vec<(usize, Session, usize, usize)> = Vec::new();
    let mut poses: Vec<Vec<Pose>> = vec![Vec::new(); feeds.len()];
    let mut round = 0;
    let mut largest_batch = 0;
    while round == 0 || !live.is_empty() {
        for (index, feed) in feeds.iter().enumerate() {
            if round == index * 10 {
                live.push((index, feed.session(), 0, 0));
            }
        }
        live.retain_mut(|(index, session, sent, words_sent)| {
            feeds[*index].send(session, sent, words_sent) || !session.is_complete()
        });
        let mut sessions: Vec<&mut Session> = live.iter_mut().map(|(_, s, _, _)| s).collect();
        loop {
            let steps = batcher.tick(&mut sessions, &mut inference).unwrap();
            largest_batch = largest_batch.max(steps);
            if steps == 0 {
                break;
            }
        }
        for (index, session, _, _) in live.iter_mut() {
            poses[*index].extend(session.take_poses());
        }
        live.retain(|(_, session, _, _)| !session.is_complete());
        round += 1;
    }
    assert!(
        largest_batch >= 3,
        "sessions did share batches ({largest_batch})"
    );
    for ((pcm, words), got) in inputs.iter().zip(&poses) {
        let alone = offline(model, pcm, words);
        assert_eq!(got.len(), alone.len());
        assert!(
            got == &alone,
            "a batched session differs from its offline run"
        );
    }
}

/// Fed up to one sample short of each frame's deadline, then that sample
/// (at the model's own rate, so no resampler delays anything): the pose of
/// frame t comes once the audio to the end of frame t + latency_frames is
/// in, and not one sample earlier.
#[test]
fn each_pose_leaves_exactly_when_its_latency_says() {
    for bundle in BUNDLES {
        let model = model(bundle);
        let rate = model.bundle.audio.sample_rate;
        let hop = model.bundle.audio.hop_length;
        let latency = model.bundle.latency_frames();
        let mut session = Session::new(model.clone(), SessionOptions::new(rate, false)).unwrap();
        let mut inference = model.inference().unwrap();
        let mut batcher = Batcher::default();
        let speech = &mary().0.samples;
        let mut pushed = 0;
        let mut push_until = |session: &mut Session, end: usize| {
            session.push_audio(&speech[pushed..end]).unwrap();
            pushed = end;
            batcher
                .run_until_idle(&mut [&mut *session], &mut inference)
                .unwrap();
            session.take_poses().map(|p| p.frame).collect::<Vec<_>>()
        };
        for frame in 0..5 {
            let needed = (frame + 1 + latency) * hop;
            let early = push_until(&mut session, needed - 1);
            assert!(
                early.is_empty(),
                "{bundle}: {early:?} before {needed} samples"
            );
            let due = push_until(&mut session, needed);
            assert_eq!(
                due,
                [frame as u64],
                "{bundle}: frame {frame} at {needed} samples"
            );
        }
    }
}
