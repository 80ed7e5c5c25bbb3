//! One WebSocket session, from its `start` to its close: reads the client's
//! messages and feeds the engine, writes the engine's poses (at once, or paced
//! at 30 fps), enforces the per-session limits, measures the latency it adds,
//! and ends with exactly one of: `end` + close 1000, `error` + its close code,
//! or a vanished peer. Everything that can go wrong becomes a [`Fault`] here
//! and is written to the client in one place (`close_with`).

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use tokio::sync::{OwnedSemaphorePermit, mpsc, watch};
use tokio::time::{Instant, sleep_until, timeout};
use tracing::{Instrument, debug, info, info_span, warn};

use super::config::Limits;
use super::protocol::{
    ClientMessage, ErrorCode, Fault, Pacing, PcmDecoder, PoseFormat, Start, end_json,
    going_away_json, pose_binary, ready_json, warning_json,
};
use super::{AppState, Phase};
use crate::engine::{Event, SessionFailure, SessionHandle, Sink, SinkClosed};
use crate::stream::{Pose, SessionError, SessionLimits, SessionOptions, Summary};

type Writer = SplitSink<WebSocket, Message>;
type Reader = SplitStream<WebSocket>;

/// Serves one upgraded connection; `permit` is its session slot.
pub async fn serve(
    socket: WebSocket,
    state: Arc<AppState>,
    permit: OwnedSemaphorePermit,
    peer: SocketAddr,
) {
    let span = info_span!("session", id = tracing::field::Empty, %peer);
    async move {
        let _permit = permit;
        state.metrics.active.inc();
        let (mut writer, mut reader) = socket.split();
        let outcome = Connection::new(&state).run(&mut writer, &mut reader).await;
        finish(&state, &mut writer, outcome).await;
        state.metrics.active.dec();
    }
    .instrument(span)
    .await
}

/// Tells a client that there is no slot for it, then closes.
pub async fn refuse_full(socket: WebSocket, state: Arc<AppState>, peer: SocketAddr) {
    let max = state.config.limits.max_sessions;
    info!(%peer, max, "refused: server full");
    state.metrics.rejected(ErrorCode::ServerFull.name());
    let fault = Fault::new(
        ErrorCode::ServerFull,
        format!("the server is serving its maximum of {max} sessions; try again later"),
    );
    let (mut writer, _) = socket.split();
    close_with(&mut writer, &fault, state.config.limits.write_timeout()).await;
}

/// How a session ended.
enum Outcome {
    /// `end` was sent; `going_away` if the server was shutting down.
    Completed {
        summary: Summary,
        going_away: bool,
    },
    Failed(Fault),
    /// The client went away (closed, reset, or never started).
    Vanished,
}

async fn finish(state: &AppState, writer: &mut Writer, outcome: Outcome) {
    let limits = &state.config.limits;
    match outcome {
        Outcome::Completed {
            summary,
            going_away,
        } => {
            info!(
                frames = summary.frames,
                audio_seconds = summary.audio_seconds,
                "session ended"
            );
            state.metrics.completed();
            let (code, reason) = if going_away {
                (ErrorCode::GoingAway.close_code(), "going_away")
            } else {
                (1000, "end")
            };
            let _ = write(writer, Message::Text(end_json(&summary).into()), limits).await;
            let _ = write(writer, close_frame(code, reason), limits).await;
        }
        Outcome::Failed(fault) => {
            info!(code = fault.code.name(), message = %fault.message, "session failed");
            state.metrics.failed(fault.code.name());
            close_with(writer, &fault, limits.write_timeout()).await;
        }
        Outcome::Vanished => debug!("client went away"),
    }
}

/// The error message, then the close frame with the error's code. A client
/// that does not read gets neither within `patience`, and is dropped.
async fn close_with(writer: &mut Writer, fault: &Fault, patience: Duration) {
    let messages = [
        Message::Text(fault.to_json().into()),
        close_frame(fault.code.close_code(), fault.code.name()),
    ];
    for message in messages {
        if !matches!(timeout(patience, writer.send(message)).await, Ok(Ok(()))) {
            return;
        }
    }
}

fn close_frame(code: u16, reason: &'static str) -> Message {
    Message::Close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }))
}

/// Writes one message within the write timeout.
async fn write(writer: &mut Writer, message: Message, limits: &Limits) -> Result<(), Stop> {
    match timeout(limits.write_timeout(), writer.send(message)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => Err(Stop::Vanished),
        Err(_) => Err(Stop::Fault(Fault::new(
            ErrorCode::SlowReader,
            format!(
                "a message could not be written within {} s: the client is not reading",
                limits.write_timeout_seconds
            ),
        ))),
    }
}

/// Why the session loop stops early.
enum Stop {
    Fault(Fault),
    Vanished,
}

impl From<Fault> for Stop {
    fn from(fault: Fault) -> Self {
        Stop::Fault(fault)
    }
}

/// The engine's side of the outbound queue: a bounded channel. When the
/// client falls so far behind that it is full, the engine drops the session
/// and the flag tells the connection why.
struct QueueSink {
    events: mpsc::Sender<Event>,
    overflowed: Arc<AtomicBool>,
}

impl Sink for QueueSink {
    fn send(&mut self, event: Event) -> Result<(), SinkClosed> {
        self.events.try_send(event).map_err(|error| {
            if matches!(error, mpsc::error::TrySendError::Full(_)) {
                self.overflowed.store(true, Ordering::Relaxed);
            }
            SinkClosed
        })
    }
}

/// What woke the session loop.
enum Input {
    Message(Option<Result<Message, axum::Error>>),
    Event(Option<Event>),
    Release,
    Ping,
    Idle,
    Phase,
}

struct Connection<'a> {
    state: &'a AppState,
    limits: &'a Limits,
    phase: watch::Receiver<Phase>,
    last_input: Instant,
}

impl<'a> Connection<'a> {
    fn new(state: &'a AppState) -> Self {
        Self {
            state,
            limits: &state.config.limits,
            phase: state.phase.subscribe(),
            last_input: Instant::now(),
        }
    }

    async fn run(mut self, writer: &mut Writer, reader: &mut Reader) -> Outcome {
        let start = match self.receive_start(reader).await {
            Ok(start) => start,
            Err(Stop::Fault(fault)) => return Outcome::Failed(fault),
            Err(Stop::Vanished) => return Outcome::Vanished,
        };
        let (sender, mut events) = mpsc::channel(self.limits.outbound_queue);
        let overflowed = Arc::new(AtomicBool::new(false));
        let sink = QueueSink {
            events: sender,
            overflowed: overflowed.clone(),
        };
        let handle = match self.state.engine.open(self.session_options(&start), sink) {
            Ok(handle) => handle,
            Err(error) => {
                return Outcome::Failed(Fault::new(ErrorCode::BadStart, error.to_string()));
            }
        };
        let id = format!("{}-{}", self.state.instance, handle.id());
        tracing::Span::current().record("id", id.as_str());
        info!(
            sample_rate = start.sample_rate,
            channels = start.channels,
            pose_pacing = start.pacing.name(),
            transcript = start.transcript,
            "session started"
        );
        let model = &self.state.model;
        let ready = ready_json(
            &id,
            &start,
            model.fps,
            handle.latency_frames(),
            &model.skeleton,
        );
        if let Err(stop) = write(writer, Message::Text(ready.into()), self.limits).await {
            return stop.into_outcome();
        }
        self.state.metrics.started();
        let mut live = Live::new(&self, start, handle);
        match live.run(&mut self, writer, reader, &mut events).await {
            Ok(outcome) => outcome,
            Err(Stop::Fault(fault)) => {
                let fault = match overflowed.load(Ordering::Relaxed) {
                    true => slow_reader(self.limits),
                    false => fault,
                };
                Outcome::Failed(fault)
            }
            Err(Stop::Vanished) => Outcome::Vanished,
        }
    }

    fn session_options(&self, start: &Start) -> SessionOptions {
        let mut options = SessionOptions::new(start.sample_rate, start.transcript);
        options.rotation = start.rotation;
        options.limits = SessionLimits {
            max_word_characters: self.limits.max_word_characters,
            max_pending_words: self.limits.max_pending_words,
        };
        options
    }

    /// Waits for the `start` message and checks it against the limits.
    async fn receive_start(&mut self, reader: &mut Reader) -> Result<Start, Stop> {
        loop {
            let message = tokio::select! {
                message = reader.next() => message,
                _ = sleep_until(self.idle_deadline()) => return Err(self.idle_fault().into()),
                _ = self.phase.changed() => {
                    let fault = Fault::new(ErrorCode::GoingAway, "the server is shutting down");
                    return Err(fault.into());
                }
            };
            let no_start = |what: &str| {
                Fault::new(
                    ErrorCode::NoStart,
                    format!("the first message must be `start`, not {what}"),
                )
            };
            match self.read(message)? {
                Some(Message::Text(text)) => {
                    return match ClientMessage::parse(&text)? {
                        ClientMessage::Start(start) => Ok(self.check_start(start)?),
                        ClientMessage::Words(_) => Err(no_start("`words`").into()),
                        ClientMessage::End => Err(no_start("`end`").into()),
                    };
                }
                Some(Message::Binary(_)) => return Err(no_start("audio").into()),
                _ => continue,
            }
        }
    }

    fn check_start(&self, start: Start) -> Result<Start, Fault> {
        let limits = self.limits;
        let rates = limits.min_sample_rate..=limits.max_sample_rate;
        if !rates.contains(&start.sample_rate) {
            return Err(Fault::new(
                ErrorCode::BadStart,
                format!(
                    "`sample_rate` {} Hz is outside the accepted {}..={} Hz",
                    start.sample_rate, limits.min_sample_rate, limits.max_sample_rate
                ),
            ));
        }
        if start.channels == 0 || start.channels > limits.max_channels {
            return Err(Fault::new(
                ErrorCode::BadStart,
                format!(
                    "`channels` {} is outside the accepted 1..={}",
                    start.channels, limits.max_channels
                ),
            ));
        }
        Ok(start)
    }

    /// Unwraps what the reader gave: `None` for control frames the loop can
    /// ignore, an error for a vanished peer or an oversized message.
    fn read(
        &mut self,
        message: Option<Result<Message, axum::Error>>,
    ) -> Result<Option<Message>, Stop> {
        match message {
            None | Some(Ok(Message::Close(_))) => Err(Stop::Vanished),
            Some(Err(error)) => {
                let text = error.to_string();
                if text.contains("Space limit exceeded") {
                    Err(Fault::new(
                        ErrorCode::MessageTooLarge,
                        format!(
                            "a message is larger than the limit of {} bytes",
                            self.limits.max_message_bytes
                        ),
                    )
                    .into())
                } else {
                    debug!(%error, "read failed");
                    Err(Stop::Vanished)
                }
            }
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => Ok(None),
            Some(Ok(message)) => {
                self.last_input = Instant::now();
                Ok(Some(message))
            }
        }
    }

    fn idle_deadline(&self) -> Instant {
        self.last_input + self.limits.idle_timeout()
    }

    fn idle_fault(&self) -> Fault {
        Fault::new(
            ErrorCode::IdleTimeout,
            format!(
                "nothing was received for {} s",
                self.limits.idle_timeout_seconds
            ),
        )
    }
}

fn slow_reader(limits: &Limits) -> Fault {
    Fault::new(
        ErrorCode::SlowReader,
        format!(
            "more than {} messages waited to be sent: the client is not reading fast enough",
            limits.outbound_queue
        ),
    )
}

impl Stop {
    fn into_outcome(self) -> Outcome {
        match self {
            Stop::Fault(fault) => Outcome::Failed(fault),
            Stop::Vanished => Outcome::Vanished,
        }
    }
}

/// A started session.
struct Live {
    handle: SessionHandle,
    start: Start,
    decoder: PcmDecoder,
    fps: f64,
    latency_frames: usize,
    /// Input is over: `end` came, or the server is draining.
    ended: bool,
    samples: u64,
    /// Poses the engine has delivered (sent or waiting for their time).
    poses_received: u64,
    first_audio: Option<Instant>,
    /// Audio seconds received by the end of each message, and when it came;
    /// the end of input is infinitely many seconds.
    arrivals: VecDeque<(f64, Instant)>,
    /// Poses waiting for their wall-clock time (realtime pacing).
    paced: VecDeque<Pose>,
    /// The summary, once the engine is done, held until the paced poses are out.
    summary: Option<Summary>,
    going_away: bool,
    ping_due: Instant,
}

impl Live {
    fn new(connection: &Connection, start: Start, handle: SessionHandle) -> Self {
        Self {
            decoder: PcmDecoder::new(start.encoding, start.channels),
            fps: connection.state.model.fps,
            latency_frames: handle.latency_frames(),
            handle,
            start,
            ended: false,
            samples: 0,
            poses_received: 0,
            first_audio: None,
            arrivals: VecDeque::new(),
            paced: VecDeque::new(),
            summary: None,
            going_away: false,
            ping_due: Instant::now() + connection.limits.ping_interval(),
        }
    }

    async fn run(
        &mut self,
        connection: &mut Connection<'_>,
        writer: &mut Writer,
        reader: &mut Reader,
        events: &mut mpsc::Receiver<Event>,
    ) -> Result<Outcome, Stop> {
        loop {
            if self.paced.is_empty()
                && let Some(summary) = self.summary.take()
            {
                return Ok(Outcome::Completed {
                    summary,
                    going_away: self.going_away,
                });
            }
            let held_back = self.holds_input_back(connection.limits);
            if held_back {
                // The idle clock does not run while the server is the one
                // not reading.
                connection.last_input = Instant::now();
            }
            let release = self.next_release();
            let idle = connection.idle_deadline();
            let input = tokio::select! {
                message = reader.next(), if !held_back => Input::Message(message),
                event = events.recv(), if self.summary.is_none() => Input::Event(event),
                _ = sleep_until(release.unwrap_or(idle)), if release.is_some() => Input::Release,
                _ = sleep_until(self.ping_due) => Input::Ping,
                _ = sleep_until(idle), if !self.ended => Input::Idle,
                _ = connection.phase.changed() => Input::Phase,
            };
            match input {
                Input::Message(message) => {
                    if let Some(message) = connection.read(message)? {
                        self.on_message(message, connection.limits)?;
                    }
                }
                Input::Event(event) => self.on_event(event, writer, connection).await?,
                Input::Release => self.release_due(writer, connection).await?,
                Input::Ping => {
                    self.ping_due = Instant::now() + connection.limits.ping_interval();
                    write(writer, Message::Ping(Default::default()), connection.limits).await?;
                }
                Input::Idle => return Err(connection.idle_fault().into()),
                Input::Phase => self.on_phase(connection, writer).await?,
            }
        }
    }

    /// Input after the end is an error, unless the end was the server's
    /// own (draining), which the client may not have seen yet.
    fn on_message(&mut self, message: Message, limits: &Limits) -> Result<(), Fault> {
        if self.going_away {
            return Ok(());
        }
        let after_end = || Fault::new(ErrorCode::AfterEnd, "a message came after `end`");
        match message {
            Message::Binary(_) if self.ended => Err(after_end()),
            Message::Binary(bytes) => self.on_audio(&bytes, limits),
            Message::Text(text) => match ClientMessage::parse(&text)? {
                _ if self.ended => Err(after_end()),
                ClientMessage::Start(_) => Err(Fault::new(ErrorCode::BadStart, "a second `start`")),
                ClientMessage::Words(words) => {
                    self.handle.add_words(words);
                    Ok(())
                }
                ClientMessage::End => {
                    self.close_input();
                    Ok(())
                }
            },
            _ => Ok(()),
        }
    }

    fn on_audio(&mut self, bytes: &[u8], limits: &Limits) -> Result<(), Fault> {
        let samples = self.decoder.decode(bytes)?;
        let now = Instant::now();
        let first = *self.first_audio.get_or_insert(now);
        self.samples += samples.len() as u64;
        let seconds = self.audio_seconds();
        if seconds > limits.max_session_seconds {
            return Err(Fault::new(
                ErrorCode::SessionTooLong,
                format!(
                    "the audio passed the limit of {} s per session",
                    limits.max_session_seconds
                ),
            ));
        }
        let lead = seconds - (now - first).as_secs_f64();
        if self.start.pacing == Pacing::Realtime && lead > limits.max_audio_lead_seconds {
            return Err(Fault::new(
                ErrorCode::TooFast,
                format!(
                    "under realtime pacing the audio ran {lead:.2} s ahead of the wall clock \
                     (limit {} s); send it at real-time pace or use pacing asap",
                    limits.max_audio_lead_seconds
                ),
            ));
        }
        self.arrivals.push_back((seconds, now));
        self.handle.push_audio(samples);
        Ok(())
    }

    /// Whether the audio received runs so far ahead of the poses that the
    /// connection should not be read for now.
    fn holds_input_back(&self, limits: &Limits) -> bool {
        let covered = self.needed_audio_seconds(self.poses_received);
        !self.ended && self.audio_seconds() - covered > limits.max_buffered_seconds
    }

    fn audio_seconds(&self) -> f64 {
        self.samples as f64 / self.start.sample_rate as f64
    }

    fn close_input(&mut self) {
        if !self.ended {
            self.ended = true;
            self.arrivals.push_back((f64::INFINITY, Instant::now()));
            self.handle.finish();
        }
    }

    async fn on_event(
        &mut self,
        event: Option<Event>,
        writer: &mut Writer,
        connection: &Connection<'_>,
    ) -> Result<(), Stop> {
        let limits = connection.limits;
        if matches!(event, Some(Event::Pose(_))) {
            self.poses_received += 1;
        }
        match event {
            Some(Event::Pose(pose)) if self.paced_now() => {
                self.send_pose(pose, writer, connection).await?
            }
            Some(Event::Pose(pose)) => self.paced.push_back(pose),
            Some(Event::Warning(warning)) => {
                write(writer, Message::Text(warning_json(&warning).into()), limits).await?
            }
            Some(Event::End(summary)) => self.summary = Some(summary),
            Some(Event::Failed(failure)) => return Err(failure_fault(failure).into()),
            // The engine dropped the session: the queue overflowed (checked
            // by the caller) or the engine stopped.
            None => return Err(slow_reader(limits).into()),
        }
        Ok(())
    }

    /// Whether poses go out as soon as they come.
    fn paced_now(&self) -> bool {
        self.start.pacing == Pacing::Asap || self.going_away
    }

    /// When the next paced pose is due: frame t goes out when the audio that
    /// makes it computable would have arrived, sent at real-time pace from
    /// the first audio on.
    fn next_release(&self) -> Option<Instant> {
        let pose = self.paced.front()?;
        let first = self.first_audio.unwrap_or_else(Instant::now);
        Some(first + Duration::from_secs_f64(self.needed_audio_seconds(pose.frame)))
    }

    fn needed_audio_seconds(&self, frame: u64) -> f64 {
        (frame + 1 + self.latency_frames as u64) as f64 / self.fps
    }

    async fn release_due(
        &mut self,
        writer: &mut Writer,
        connection: &Connection<'_>,
    ) -> Result<(), Stop> {
        let now = Instant::now();
        while self.next_release().is_some_and(|at| at <= now)
            || (self.going_away && !self.paced.is_empty())
        {
            let pose = self.paced.pop_front().expect("checked non-empty");
            self.send_pose(pose, writer, connection).await?;
        }
        Ok(())
    }

    async fn send_pose(
        &mut self,
        pose: Pose,
        writer: &mut Writer,
        connection: &Connection<'_>,
    ) -> Result<(), Stop> {
        let message = match self.start.pose_format {
            PoseFormat::Json => Message::Text(pose.to_json().into()),
            PoseFormat::Binary => Message::Binary(pose_binary(&pose).into()),
        };
        write(writer, message, connection.limits).await?;
        let metrics = &connection.state.metrics;
        metrics.frames.inc();
        if let Some(arrived) = self.computable_since(pose.frame) {
            metrics
                .added_latency
                .observe(arrived.elapsed().as_secs_f64());
        }
        Ok(())
    }

    /// When the input that made frame `frame` computable arrived.
    fn computable_since(&mut self, frame: u64) -> Option<Instant> {
        // Frames are asked for in order, so earlier arrivals are done with.
        let needed = self.needed_audio_seconds(frame) - 1e-9;
        while self
            .arrivals
            .front()
            .is_some_and(|&(seconds, _)| seconds < needed)
        {
            self.arrivals.pop_front();
        }
        self.arrivals.front().map(|&(_, at)| at)
    }

    async fn on_phase(
        &mut self,
        connection: &mut Connection<'_>,
        writer: &mut Writer,
    ) -> Result<(), Stop> {
        let phase = *connection.phase.borrow_and_update();
        match phase {
            Phase::Serving => Ok(()),
            Phase::Draining => {
                if !self.going_away {
                    self.going_away = true;
                    let grace = connection.state.config.grace_seconds;
                    write(
                        writer,
                        Message::Text(going_away_json(grace).into()),
                        connection.limits,
                    )
                    .await?;
                    self.close_input();
                    self.release_due(writer, connection).await?;
                }
                Ok(())
            }
            Phase::Closing => {
                warn!("grace period over before the session finished");
                Err(Fault::new(
                    ErrorCode::GoingAway,
                    "the server is shutting down and the grace period is over",
                )
                .into())
            }
        }
    }
}

/// The client's view of a failure inside the engine; internal detail stays
/// in the log.
fn failure_fault(failure: SessionFailure) -> Fault {
    match failure {
        SessionFailure::Input(SessionError::AfterEnd) => {
            Fault::new(ErrorCode::AfterEnd, SessionError::AfterEnd.to_string())
        }
        SessionFailure::Input(error) => Fault::new(ErrorCode::BadWords, error.to_string()),
        SessionFailure::Inference(detail) => {
            warn!(%detail, "inference failed");
            Fault::new(
                ErrorCode::Internal,
                "inference failed; the server log has the details",
            )
        }
    }
}
