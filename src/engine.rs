//! The inference engine: dedicated threads that own the live sessions and run
//! the due steps of all of them as batches (`stream::Batcher`), so that the
//! cost of a graph call is shared by every session that needs a step now.
//!
//! Callers talk to a session through a [`SessionHandle`] (audio, words, end)
//! and get its output through the [`Sink`] they opened it with. Commands
//! travel over one channel per thread, so each session's input is applied in
//! the order it was sent; a thread applies every waiting command before each
//! batch, so a batch holds every session whose step is due at that moment.
//! The engine is runtime-agnostic: a sink may feed a tokio channel, a std
//! channel or a file.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::audio::AudioError;
use crate::model::{Inference, Model, ModelError};
use crate::stream::{Batcher, Pose, Session, SessionError, SessionOptions, Summary, Warning};
use crate::text::WordSpan;

/// What a session produces, in order; `End` or `Failed` is its last event.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Pose(Pose),
    Warning(Warning),
    End(Summary),
    Failed(SessionFailure),
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionFailure {
    #[error(transparent)]
    Input(#[from] SessionError),
    #[error("inference failed: {0}")]
    Inference(String),
}

/// Where a session's events go. Returning `Err` (the receiver is gone, or
/// too far behind) ends the session at once; other sessions do not notice.
pub trait Sink: Send + 'static {
    fn send(&mut self, event: Event) -> Result<(), SinkClosed>;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SinkClosed;

impl Sink for Sender<Event> {
    fn send(&mut self, event: Event) -> Result<(), SinkClosed> {
        Sender::send(self, event).map_err(|_| SinkClosed)
    }
}

/// Told about every engine tick that stepped at least one session (for
/// metrics); called on the inference thread, so it must be quick.
pub trait TickObserver: Send + Sync + 'static {
    fn tick(&self, steps: usize, duration: Duration);
}

/// No observer.
impl TickObserver for () {
    fn tick(&self, _steps: usize, _duration: Duration) {}
}

enum Command {
    Open(u64, Box<Session>, Box<dyn Sink>),
    Audio(u64, Vec<f32>),
    Words(u64, Vec<WordSpan>),
    Finish(u64),
    Close(u64),
    /// Ends the thread, dropping its sessions.
    Stop,
}

/// The inference threads.
pub struct Engine {
    model: Arc<Model>,
    workers: Vec<Worker>,
    next_id: AtomicU64,
}

struct Worker {
    commands: Sender<Command>,
    thread: Option<JoinHandle<()>>,
}

impl Engine {
    /// Starts `threads` inference threads (at least one) on `model`.
    pub fn start(model: Arc<Model>, threads: usize) -> Result<Engine, ModelError> {
        Self::start_observed(model, threads, Arc::new(()))
    }

    /// As `start`, telling `observer` about every tick.
    pub fn start_observed(
        model: Arc<Model>,
        threads: usize,
        observer: Arc<dyn TickObserver>,
    ) -> Result<Engine, ModelError> {
        let workers = (0..threads.max(1))
            .map(|index| {
                let inference = model.inference()?;
                let (commands, inbox) = mpsc::channel();
                let observer = observer.clone();
                let thread = std::thread::Builder::new()
                    .name(format!("recell-engine-{index}"))
                    .spawn(move || WorkerLoop::new(inference, inbox, observer).run())
                    .expect("the OS starts a thread");
                Ok(Worker {
                    commands,
                    thread: Some(thread),
                })
            })
            .collect::<Result<_, ModelError>>()?;
        Ok(Engine {
            model,
            workers,
            next_id: AtomicU64::new(0),
        })
    }

    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    /// Opens a session; its events go to `sink`.
    pub fn open(
        &self,
        options: SessionOptions,
        sink: impl Sink,
    ) -> Result<SessionHandle, AudioError> {
        let session = Session::new(self.model.clone(), options)?;
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let worker = &self.workers[(id % self.workers.len() as u64) as usize];
        let commands = worker.commands.clone();
        // A worker only stops when the engine is dropped, which outlives
        // this call: the send cannot fail.
        let _ = commands.send(Command::Open(id, Box::new(session), Box::new(sink)));
        Ok(SessionHandle {
            id,
            commands,
            latency_frames: self.model.bundle.latency_frames(),
        })
    }
}

/// Dropping the engine stops its threads; sessions still open end without
/// further events (their sinks are dropped).
impl Drop for Engine {
    fn drop(&mut self) {
        for worker in &mut self.workers {
            let _ = worker.commands.send(Command::Stop);
            if let Some(thread) = worker.thread.take() {
                let _ = thread.join();
            }
        }
    }
}

/// The caller's side of one session. Dropping it closes the session.
pub struct SessionHandle {
    id: u64,
    commands: Sender<Command>,
    latency_frames: usize,
}

impl SessionHandle {
    pub fn id(&self) -> u64 {
        self.id
    }

    /// See `Session::latency_frames`.
    pub fn latency_frames(&self) -> usize {
        self.latency_frames
    }

    /// Mono samples at the session's rate.
    pub fn push_audio(&self, samples: Vec<f32>) {
        self.send(Command::Audio(self.id, samples));
    }

    pub fn add_words(&self, words: Vec<WordSpan>) {
        self.send(Command::Words(self.id, words));
    }

    /// No more input; the session ends with `Event::End` once its tail is out.
    pub fn finish(&self) {
        self.send(Command::Finish(self.id));
    }

    fn send(&self, command: Command) {
        // After the engine stopped there is no one to tell; the handle's
        // sink has been dropped, which its owner sees.
        let _ = self.commands.send(command);
    }
}

impl Drop for SessionHandle {
    fn drop(&mut self) {
        self.send(Command::Close(self.id));
    }
}

struct Live {
    id: u64,
    session: Session,
    sink: Box<dyn Sink>,
}

/// One inference thread: applies commands, runs batches, delivers events.
struct WorkerLoop {
    inference: Inference,
    inbox: Receiver<Command>,
    live: Vec<Live>,
    batcher: Batcher,
    observer: Arc<dyn TickObserver>,
    open: bool,
}

impl WorkerLoop {
    fn new(
        inference: Inference,
        inbox: Receiver<Command>,
        observer: Arc<dyn TickObserver>,
    ) -> Self {
        Self {
            inference,
            inbox,
            live: Vec::new(),
            batcher: Batcher::default(),
            observer,
            open: true,
        }
    }

    fn run(mut self) {
        while self.open || !self.live.is_empty() {
            let busy = self.live.iter().any(|l| l.session.has_due_step());
            self.apply_commands(!busy);
            self.step_batch();
            self.deliver();
            if !self.open && !self.live.iter().any(|l| l.session.has_due_step()) {
                break;
            }
        }
    }

    /// Applies every waiting command; when idle, first waits for one.
    fn apply_commands(&mut self, wait: bool) {
        if wait && self.open {
            match self.inbox.recv() {
                Ok(command) => self.apply(command),
                Err(_) => self.open = false,
            }
        }
        loop {
            match self.inbox.try_recv() {
                Ok(command) => self.apply(command),
                Err(TryRecvError::Empty) => return,
                Err(TryRecvError::Disconnected) => {
                    self.open = false;
                    return;
                }
            }
        }
    }

    fn apply(&mut self, command: Command) {
        let (id, result) = match command {
            Command::Open(id, session, sink) => {
                self.live.push(Live {
                    id,
                    session: *session,
                    sink,
                });
                return;
            }
            Command::Close(id) => {
                self.live.retain(|l| l.id != id);
                return;
            }
            Command::Stop => {
                self.live.clear();
                self.open = false;
                return;
            }
            Command::Audio(id, samples) => (id, self.with(id, |s| s.push_audio(&samples))),
            Command::Words(id, words) => (id, self.with(id, |s| s.add_words(&words))),
            Command::Finish(id) => (id, self.with(id, Session::finish)),
        };
        if let Some(Err(error)) = result {
            self.fail(id, SessionFailure::Input(error));
        }
    }

    /// Runs `f` on session `id` if it is still live.
    fn with<T>(&mut self, id: u64, f: impl FnOnce(&mut Session) -> T) -> Option<T> {
        self.live
            .iter_mut()
            .find(|l| l.id == id)
            .map(|l| f(&mut l.session))
    }

    fn fail(&mut self, id: u64, failure: SessionFailure) {
        if let Some(index) = self.live.iter().position(|l| l.id == id) {
            let mut live = self.live.swap_remove(index);
            let _ = live.sink.send(Event::Failed(failure));
        }
    }

    fn step_batch(&mut self) {
        let mut sessions: Vec<&mut Session> =
            self.live.iter_mut().map(|l| &mut l.session).collect();
        let started = Instant::now();
        match self.batcher.tick(&mut sessions, &mut self.inference) {
            Ok(0) => {}
            Ok(steps) => self.observer.tick(steps, started.elapsed()),
            Err(error) => {
                // A graph that fails fails every session of the batch alike.
                let failure = SessionFailure::Inference(error.to_string());
                for mut live in self.live.drain(..) {
                    let _ = live.sink.send(Event::Failed(failure.clone()));
                }
            }
        }
    }

    /// Sends each session's new events; ends sessions that are complete or
    /// whose sink is closed.
    fn deliver(&mut self) {
        self.live.retain_mut(|live| {
            let session = &mut live.session;
            let sink = &mut live.sink;
            let warnings = session
                .take_warnings()
                .try_for_each(|w| sink.send(Event::Warning(w)));
            let sent = warnings.and_then(|()| {
                session
                    .take_poses()
                    .try_for_each(|p| sink.send(Event::Pose(p)))
            });
            if sent.is_err() {
                return false;
            }
            if session.is_complete() {
                let _ = live.sink.send(Event::End(session.summary()));
                return false;
            }
            true
        });
    }
}
