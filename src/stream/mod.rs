//! Streams of speech becoming poses, with no sockets, threads or clocks:
//! [`Session`] is one stream's state machine (its options, limits, warnings
//! and errors are in `terms`), [`Batcher`] runs the due work of many sessions
//! as batches, [`Pose`] is an output frame. Offline generation
//! ([`generate`]) is a session fed a whole recording at once and run to the
//! end, so a live stream with any chunking gives exactly its output.

pub mod batch;
pub mod pose;
pub mod session;
pub mod terms;

use std::sync::Arc;

pub use batch::Batcher;
pub use pose::{Pose, RotationFormat};
pub use session::Session;
pub use terms::{SessionError, SessionLimits, SessionOptions, Summary, Warning, WarningCode};

use crate::audio::{AudioError, Pcm};
use crate::model::{Model, ModelError};
use crate::motion::retarget::Retargeter;
use crate::text::WordSpan;

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error(transparent)]
    Audio(#[from] AudioError),
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Everything a finished stream produced.
#[derive(Debug, Clone)]
pub struct Generation {
    pub poses: Vec<Pose>,
    pub warnings: Vec<Warning>,
    pub summary: Summary,
}

/// The poses of a whole recording (mono samples) and, if there is a
/// transcript, its words, on the bundle's skeleton or retargeted onto `target`.
pub fn generate(
    model: &Arc<Model>,
    pcm: &Pcm,
    words: Option<&[WordSpan]>,
    rotation: RotationFormat,
    target: Option<Arc<Retargeter>>,
) -> Result<Generation, GenerateError> {
    let mut options = SessionOptions::new(pcm.sample_rate, words.is_some());
    options.rotation = rotation;
    options.target = target;
    options.limits.max_pending_words = usize::MAX;
    let mut session = Session::new(model.clone(), options)?;
    if let Some(words) = words {
        session.add_words(words)?;
    }
    session.push_audio(&pcm.samples)?;
    session.finish()?;
    let mut inference = model.inference()?;
    Batcher::default().run_until_idle(&mut [&mut session], &mut inference)?;
    Ok(Generation {
        poses: session.take_poses().collect(),
        warnings: session.take_warnings().collect(),
        summary: session.summary(),
    })
}
