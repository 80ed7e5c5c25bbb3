//! The inference engine: dedicated threads that own the live sessions and run
//! the due steps of all of them as batches (`stream::Batcher`), so that the
//! cost of a graph call is shared by every session that needs a step now.
//!
//! Callers talk to a session through a [`SessionHandle`] (audio, words, end)
//! and get its output through the [`Sink`] they opened it with. Commands
//! travel over one channel per thread, so each session's input is applied in
//! the order it was sent; a thread applies every waiting command before each
//! batch, so a batch sees every step due at that moment. Which of them a tick
//! takes, and whether it first waits for more, is the batching policy's
//! ([`schedule`]). The engine is runtime-agnostic: a sink may feed a tokio
//! channel, a std channel or a file. Each pose comes with the moments its
//! step passed through the thread ([`StepTimes`]), and the observer hears how
//! long input waited in the channel, so that the server can say where a
//! frame's latency goes.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::audio::AudioError;
use crate::model::{Inference, Model, ModelError};
use crate::stream::{Batcher, Pose, Session, SessionError, SessionOptions, Summary, Warning};
use crate::text::WordSpan;

mod schedule;

pub use schedule::BatchPolicy;
use schedule::{Choice, DueRate, DueStep, Next, Queue};

/// What a session produces, in order; `End` or `Failed` is its last event.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A pose, with the times of the step that completed it (none for the
    /// last poses of a session, which its end completes without a step).
    Pose(Pose, Option<StepTimes>),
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

/// When the step that completed a pose went through its engine thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepTimes {
    /// The input that made the step due was applied by the thread.
    pub due: Instant,
    /// The tick that ran the step began and ended.
    pub tick_started: Instant,
    pub tick_ended: Instant,
    /// The step was due only once input ended: the session's last steps,
    /// which `end` makes due together and which then run one per tick.
    pub after_end: bool,
}

impl Sink for Sender<Event> {
    fn send(&mut self, event: Event) -> Result<(), SinkClosed> {
        Sender::send(self, event).map_err(|_| SinkClosed)
    }
}

/// Told about every engine tick that stepped at least one session and about
/// every audio chunk applied (for metrics); called on the inference thread,
/// so it must be quick.
pub trait TickObserver: Send + Sync + 'static {
    fn tick(&self, steps: usize, duration: Duration);
    /// An audio chunk waited `queued` between `push_audio` and being applied.
    fn audio_applied(&self, queued: Duration) {
        let _ = queued;
    }
}

/// No observer.
impl TickObserver for () {
    fn tick(&self, _steps: usize, _duration: Duration) {}
}

enum Command {
    Open(u64, Box<Session>, Box<dyn Sink>),
    /// Samples, and when they were sent.
    Audio(u64, Vec<f32>, Instant),
    Words(u64, Vec<WordSpan>),
    Finish(u64),
    Close(u64),
    /// Ends the thread, dropping its sessions.
    Stop,
}

/// How the engine runs.
#[derive(Clone)]
pub struct EngineOptions {
    /// Inference threads (at least one); sessions are spread over them.
    pub threads: usize,
    /// How each thread batches the steps of its sessions.
    pub batching: BatchPolicy,
    pub observer: Arc<dyn TickObserver>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            threads: 1,
            batching: BatchPolicy::default(),
            observer: Arc::new(()),
        }
    }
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
    /// Starts `threads` inference threads (at least one) on `model`, with
    /// the default options otherwise.
    pub fn start(model: Arc<Model>, threads: usize) -> Result<Engine, ModelError> {
        Self::with_options(
            model,
            EngineOptions {
                threads,
                ..EngineOptions::default()
            },
        )
    }

    pub fn with_options(model: Arc<Model>, options: EngineOptions) -> Result<Engine, ModelError> {
        let workers = (0..options.threads.max(1))
            .map(|index| {
                let inference = model.inference()?;
                let (commands, inbox) = mpsc::channel();
                let worker = WorkerLoop::new(inference, inbox, &options);
                let thread = std::thread::Builder::new()
                    .name(format!("recell-engine-{index}"))
                    .spawn(move || worker.run())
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
            latency_ms: self.model.bundle.latency_ms(),
            fps: self.model.bundle.fps,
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
    latency_ms: f64,
    fps: f64,
}

impl SessionHandle {
    pub fn id(&self) -> u64 {
        self.id
    }

    /// See `Session::latency_frames`.
    pub fn latency_frames(&self) -> usize {
        self.latency_frames
    }

    /// The same in milliseconds.
    pub fn latency_ms(&self) -> f64 {
        self.latency_ms
    }

    /// Poses per second.
    pub fn fps(&self) -> f64 {
        self.fps
    }

    /// Mono samples at the session's rate.
    pub fn push_audio(&self, samples: Vec<f32>) {
        self.send(Command::Audio(self.id, samples, Instant::now()));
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
    /// When each of its due steps fell due, oldest first: the moment the
    /// input that made it due was applied. Under load several wait at once,
    /// each from its own input.
    due_times: VecDeque<Instant>,
    /// The times of the step the last tick ran for it, for its next poses.
    stepped: Option<StepTimes>,
}

/// One inference thread: applies commands, runs batches, delivers events.
struct WorkerLoop {
    inference: Inference,
    inbox: Receiver<Command>,
    live: Vec<Live>,
    batcher: Batcher,
    /// Per live session, its due step, and whether this tick takes it (kept
    /// between ticks to spare allocations).
    due: Vec<Option<DueStep>>,
    choice: Choice,
    due_rate: DueRate,
    observer: Arc<dyn TickObserver>,
    batching: BatchPolicy,
    open: bool,
}

/// How long `apply_commands` may wait for the first command.
enum Wait {
    Forever,
    Until(Instant),
    No,
}

impl WorkerLoop {
    fn new(inference: Inference, inbox: Receiver<Command>, options: &EngineOptions) -> Self {
        Self {
            inference,
            inbox,
            live: Vec::new(),
            batcher: Batcher::default(),
            due: Vec::new(),
            choice: Choice::default(),
            due_rate: DueRate::new(Instant::now()),
            observer: options.observer.clone(),
            batching: options.batching,
            open: true,
        }
    }

    /// Applies commands and runs batches: idle, it waits for a command;
    /// with steps due, it gathers input while the policy says so, then runs
    /// one batch.
    fn run(mut self) {
        while self.open || !self.live.is_empty() {
            let now = Instant::now();
            let Some(queue) = self.queue(now) else {
                if !self.open {
                    break;
                }
                self.apply_commands(Wait::Forever);
                // Input alone can finish a session (an end with no frame to
                // compute) or raise warnings.
                self.deliver();
                continue;
            };
            if let Next::Gather(until) = self.batching.next(&queue, now) {
                self.apply_commands(Wait::Until(until));
                continue;
            }
            self.apply_commands(Wait::No);
            self.step_batch();
            self.deliver();
        }
    }

    /// The due steps as the policy sees them; none when no step is due.
    fn queue(&mut self, now: Instant) -> Option<Queue> {
        let mut due = 0;
        let mut oldest: Option<Instant> = None;
        for step in self.live.iter().filter_map(|live| due_step(live, now)) {
            due += 1;
            oldest = Some(oldest.map_or(step.since, |o| o.min(step.since)));
        }
        Some(Queue {
            due,
            oldest: oldest?,
            more_can_join: self.open && due < self.live.len(),
            rate: self.due_rate.per_second(now),
        })
    }

    /// Applies every waiting command, first waiting for one as `wait` says.
    fn apply_commands(&mut self, wait: Wait) {
        let first = match wait {
            Wait::Forever => self
                .inbox
                .recv()
                .map_err(|_| RecvTimeoutError::Disconnected),
            Wait::Until(deadline) => self
                .inbox
                .recv_timeout(deadline.saturating_duration_since(Instant::now())),
            Wait::No => Err(RecvTimeoutError::Timeout),
        };
        match first {
            Ok(command) => self.apply(command),
            Err(RecvTimeoutError::Disconnected) => self.open = false,
            Err(RecvTimeoutError::Timeout) => {}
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
                    due_times: VecDeque::new(),
                    stepped: None,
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
            Command::Audio(id, samples, sent) => {
                self.observer.audio_applied(sent.elapsed());
                (id, self.with(id, |s| s.push_audio(&samples)))
            }
            Command::Words(id, words) => (id, self.with(id, |s| s.add_words(&words))),
            Command::Finish(id) => (id, self.with(id, Session::finish)),
        };
        if let Some(Err(error)) = result {
            self.fail(id, SessionFailure::Input(error));
        }
    }

    /// Runs `f` on session `id` if it is still live, and notes when input
    /// made a step of it due.
    fn with<T>(&mut self, id: u64, f: impl FnOnce(&mut Session) -> T) -> Option<T> {
        let live = self.live.iter_mut().find(|l| l.id == id)?;
        let result = f(&mut live.session);
        let due = live.session.due_steps();
        if live.due_times.len() < due {
            let now = Instant::now();
            self.due_rate.note(due - live.due_times.len(), now);
            live.due_times.resize(due, now);
        }
        Some(result)
    }

    fn fail(&mut self, id: u64, failure: SessionFailure) {
        if let Some(index) = self.live.iter().position(|l| l.id == id) {
            let mut live = self.live.swap_remove(index);
            let _ = live.sink.send(Event::Failed(failure));
        }
    }

    /// Runs one tick over the due steps the policy chooses.
    fn step_batch(&mut self) {
        let now = Instant::now();
        self.due.clear();
        self.due
            .extend(self.live.iter().map(|live| due_step(live, now)));
        let chosen = self.choice.choose(&self.due, self.batching.max_batch);
        let mut sessions: Vec<&mut Session> = self
            .live
            .iter_mut()
            .zip(chosen)
            .filter(|(_, chosen)| **chosen)
            .map(|(live, _)| &mut live.session)
            .collect();
        let started = Instant::now();
        match self.batcher.tick(&mut sessions, &mut self.inference) {
            Ok(0) => {}
            Ok(steps) => {
                let ended = Instant::now();
                self.observer.tick(steps, ended - started);
                self.stamp_stepped(started, ended);
            }
            Err(error) => {
                // A graph that fails fails every session of the batch alike.
                let failure = SessionFailure::Inference(error.to_string());
                for mut live in self.live.drain(..) {
                    let _ = live.sink.send(Event::Failed(failure.clone()));
                }
            }
        }
    }

    /// Each session the tick stepped keeps its step's due time and the
    /// tick's times for the poses it completed.
    fn stamp_stepped(&mut self, tick_started: Instant, tick_ended: Instant) {
        let stepped = self
            .live
            .iter_mut()
            .zip(&self.due)
            .zip(self.choice.chosen());
        for ((live, step), _) in stepped.filter(|(_, chosen)| **chosen) {
            if let (Some(step), Some(due)) = (step, live.due_times.pop_front()) {
                live.stepped = Some(StepTimes {
                    due,
                    tick_started,
                    tick_ended,
                    after_end: step.after_end,
                });
            }
        }
    }

    /// Sends each session's new events; ends sessions that are complete or
    /// whose sink is closed.
    fn deliver(&mut self) {
        self.live.retain_mut(|live| {
            let session = &mut live.session;
            let sink = &mut live.sink;
            let stepped = live.stepped.take();
            let warnings = session
                .take_warnings()
                .try_for_each(|w| sink.send(Event::Warning(w)));
            let sent = warnings.and_then(|()| {
                session
                    .take_poses()
                    .try_for_each(|p| sink.send(Event::Pose(p, stepped)))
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

/// A live session's due step, if it has one: when it fell due (now, for a
/// step no input is on record for) and whether only the end made it due.
fn due_step(live: &Live, now: Instant) -> Option<DueStep> {
    live.session.has_due_step().then(|| DueStep {
        after_end: live.session.due_step_needs_end(),
        since: live.due_times.front().copied().unwrap_or(now),
    })
}
