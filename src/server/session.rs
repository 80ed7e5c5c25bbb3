//! One WebSocket connection, from its upgrade to its close: waits for
//! `start` and checks it, opens the engine session, sends `ready`, hands the
//! started session to [`Live`], and ends with exactly one of: `end` + close
//! 1000, `error` + its close code, or a vanished peer. Everything that can go
//! wrong becomes a [`Fault`] and is written to the client in one place
//! (`close_with`).

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use tokio::sync::{OwnedSemaphorePermit, mpsc, watch};
use tokio::time::{Instant, sleep_until, timeout};
use tracing::{Instrument, debug, info, info_span};

use super::config::Limits;
use super::live::Live;
use super::models::Served;
use super::protocol::{ClientMessage, ErrorCode, Fault, Start, end_json, ready_json};
use super::targets::Target;
use super::{AppState, Phase};
use crate::engine::{Event, Sink, SinkClosed};
use crate::stream::{SessionLimits, SessionOptions, Summary};

pub(super) type Writer = SplitSink<WebSocket, Message>;
pub(super) type Reader = SplitStream<WebSocket>;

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

/// Why there is no room for another session.
pub(super) enum Full {
    /// `--max-sessions` are open.
    Sessions(usize),
    /// The measured load leaves no room (`--max-cpu-load`) beside `open`
    /// sessions.
    Load {
        reading: super::capacity::Reading,
        open: usize,
        cpus: f64,
        max_load: f64,
    },
}

impl Full {
    fn message(&self) -> String {
        match self {
            Self::Sessions(max) => {
                format!("the server is serving its maximum of {max} sessions; try again later")
            }
            Self::Load {
                reading,
                open,
                cpus,
                max_load,
            } => format!(
                "{open} sessions are open and the CPU limit ({:.0} % of {cpus} CPU, --max-cpu-load) \
                 leaves no room for another: the load is {:.0} % with {} sessions counted in it, \
                 and at {:.1} % per further session the limit holds {}; try again later",
                max_load * 100.0,
                reading.load * 100.0,
                reading.counted,
                reading.share * 100.0,
                reading.capacity,
            ),
        }
    }
}

/// Tells a client that there is no room for it, then closes.
pub async fn refuse_full(socket: WebSocket, state: Arc<AppState>, peer: SocketAddr, full: Full) {
    let message = full.message();
    info!(%peer, %message, "refused: server full");
    state.metrics.rejected(ErrorCode::ServerFull.name());
    let fault = Fault::new(ErrorCode::ServerFull, message);
    let (mut writer, _) = socket.split();
    close_with(&mut writer, &fault, state.config.limits.write_timeout()).await;
}

/// How a session ended.
pub(super) enum Outcome {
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
pub(super) async fn write(
    writer: &mut Writer,
    message: Message,
    limits: &Limits,
) -> Result<(), Stop> {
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
pub(super) enum Stop {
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

/// A client's connection: the server's state and limits, shutdown phases,
/// and when the client last sent anything.
pub(super) struct Connection<'a> {
    pub(super) state: &'a AppState,
    pub(super) limits: &'a Limits,
    pub(super) phase: watch::Receiver<Phase>,
    pub(super) last_input: Instant,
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
        let (start, served, target) = match self.receive_start(reader).await {
            Ok(accepted) => accepted,
            Err(Stop::Fault(fault)) => return Outcome::Failed(fault),
            Err(Stop::Vanished) => return Outcome::Vanished,
        };
        let (sender, mut events) = mpsc::channel(self.limits.outbound_queue);
        let overflowed = Arc::new(AtomicBool::new(false));
        let sink = QueueSink {
            events: sender,
            overflowed: overflowed.clone(),
        };
        let handle = match served
            .engine
            .open(self.session_options(&start, target.as_ref()), sink)
        {
            Ok(handle) => handle,
            Err(error) => {
                return Outcome::Failed(Fault::new(ErrorCode::BadStart, error.to_string()));
            }
        };
        let id = format!("{}-{}", self.state.instance, handle.id());
        tracing::Span::current().record("id", id.as_str());
        info!(
            model = served.name,
            sample_rate = start.sample_rate,
            channels = start.channels,
            pose_pacing = start.pacing.name(),
            transcript = start.transcript,
            "session started"
        );
        let skeleton = target.as_ref().map(|t| t.retargeter.target().to_json());
        let ready = ready_json(
            &id,
            &start,
            &served.name,
            &handle,
            skeleton.as_ref().unwrap_or(&served.skeleton),
            target.as_ref().map(|t| t.name.as_str()),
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

    fn session_options(&self, start: &Start, target: Option<&Target>) -> SessionOptions {
        let mut options = SessionOptions::new(start.sample_rate, start.transcript);
        options.rotation = start.rotation;
        options.target = target.map(|t| t.retargeter.clone());
        options.limits = SessionLimits {
            max_word_characters: self.limits.max_word_characters,
            max_pending_words: self.limits.max_pending_words,
        };
        options
    }

    /// Waits for the `start` message and checks it against the limits; its
    /// model and its target, if it names one, come back resolved.
    async fn receive_start(
        &mut self,
        reader: &mut Reader,
    ) -> Result<(Start, &'a Served, Option<Target>), Stop> {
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

    fn check_start(&self, start: Start) -> Result<(Start, &'a Served, Option<Target>), Fault> {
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
        let bad_start = |message| Fault::new(ErrorCode::BadStart, message);
        let served = (self.state.models)
            .resolve(start.model.as_deref())
            .map_err(bad_start)?;
        let target = (start.target.as_ref())
            .map(|spec| served.targets.resolve(spec))
            .transpose()
            .map_err(bad_start)?;
        Ok((start, served, target))
    }

    /// Unwraps what the reader gave: `None` for control frames the loop can
    /// ignore, an error for a vanished peer or an oversized message.
    pub(super) fn read(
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

    pub(super) fn idle_deadline(&self) -> Instant {
        self.last_input + self.limits.idle_timeout()
    }

    pub(super) fn idle_fault(&self) -> Fault {
        Fault::new(
            ErrorCode::IdleTimeout,
            format!(
                "nothing was received for {} s",
                self.limits.idle_timeout_seconds
            ),
        )
    }
}

pub(super) fn slow_reader(limits: &Limits) -> Fault {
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
