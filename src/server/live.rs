//! A started session, from `ready` to its last pose: feeds the client's
//! audio, words and `end` to the engine, sends the engine's poses at once or
//! paced to the audio clock, pings, holds input back while the client is far
//! ahead, and measures each frame: the latency it adds and how long it spent
//! in each stage of its path (`Stage`), from the engine's [`StepTimes`] and
//! its own encoding and writing.

use std::collections::VecDeque;
use std::time::Duration;

use axum::extract::ws::Message;
use futures_util::StreamExt;
use tokio::sync::mpsc;
use tokio::time::{Instant, sleep_until};
use tracing::warn;

use super::Phase;
use super::config::Limits;
use super::metrics::Stage;
use super::protocol::{
    ClientMessage, ErrorCode, Fault, Pacing, PcmDecoder, PoseFormat, Start, going_away_json,
    pose_binary, warning_json,
};
use super::session::{Connection, Outcome, Reader, Stop, Writer, write};
use crate::engine::{Event, SessionFailure, SessionHandle, StepTimes};
use crate::stream::{Pose, SessionError, Summary};

/// A pose on its way to the client, with what its stage metrics need.
struct Outgoing {
    pose: Pose,
    stepped: Option<StepTimes>,
    /// When the session's task received it from the engine.
    received: Instant,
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

/// A started session.
pub(super) struct Live {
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
    paced: VecDeque<Outgoing>,
    /// The summary, once the engine is done, held until the paced poses are out.
    summary: Option<Summary>,
    going_away: bool,
    ping_due: Instant,
}

impl Live {
    pub(super) fn new(connection: &Connection, start: Start, handle: SessionHandle) -> Self {
        Self {
            decoder: PcmDecoder::new(start.encoding, start.channels),
            fps: handle.fps(),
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

    pub(super) async fn run(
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
        match event {
            Some(Event::Pose(pose, stepped)) => {
                self.poses_received += 1;
                let outgoing = Outgoing {
                    pose,
                    stepped,
                    received: Instant::now(),
                };
                if self.paced_now() {
                    self.send_pose(outgoing, writer, connection).await?
                } else {
                    self.paced.push_back(outgoing)
                }
            }
            Some(Event::Warning(warning)) => {
                write(writer, Message::Text(warning_json(&warning).into()), limits).await?
            }
            Some(Event::End(summary)) => self.summary = Some(summary),
            Some(Event::Failed(failure)) => return Err(failure_fault(failure).into()),
            // The engine dropped the session: the queue overflowed (the
            // caller tells it by its flag and says `slow_reader`) or the
            // engine's thread stopped.
            None => return Err(engine_stopped().into()),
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
        let pose = &self.paced.front()?.pose;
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
            let outgoing = self.paced.pop_front().expect("checked non-empty");
            self.send_pose(outgoing, writer, connection).await?;
        }
        Ok(())
    }

    async fn send_pose(
        &mut self,
        outgoing: Outgoing,
        writer: &mut Writer,
        connection: &Connection<'_>,
    ) -> Result<(), Stop> {
        let pose = &outgoing.pose;
        let encoding = Instant::now();
        let message = match self.start.pose_format {
            PoseFormat::Json => Message::Text(pose.to_json().into()),
            PoseFormat::Binary => Message::Binary(pose_binary(pose).into()),
        };
        let writing = Instant::now();
        write(writer, message, connection.limits).await?;
        let written = Instant::now();
        let metrics = &connection.state.metrics;
        metrics.frames.inc();
        let arrived = self.computable_since(pose.frame);
        if let Some(arrived) = arrived {
            metrics
                .added_latency
                .observe((written - arrived).as_secs_f64());
        }
        if let Some(stepped) = outgoing.stepped {
            if let Some(arrived) = arrived {
                let hold = stepped.due.saturating_duration_since(arrived.into_std());
                metrics.stage(Stage::AudioHold, hold);
            }
            let received = outgoing.received.into_std();
            let wait = match stepped.after_end {
                true => Stage::WaitAfterEnd,
                false => Stage::WaitForTick,
            };
            metrics.stage(wait, stepped.tick_started - stepped.due);
            metrics.stage(Stage::Tick, stepped.tick_ended - stepped.tick_started);
            let delivery = received.saturating_duration_since(stepped.tick_ended);
            metrics.stage(Stage::Delivery, delivery);
        }
        metrics.stage(Stage::PacingHold, encoding - outgoing.received);
        metrics.stage(Stage::Encode, writing - encoding);
        metrics.stage(Stage::Write, written - writing);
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

/// Not logged here: a queue that overflowed ends the same way, and a thread
/// that panicked has said so on stderr.
fn engine_stopped() -> Fault {
    Fault::new(
        ErrorCode::Internal,
        "the inference engine stopped; the server log has the details",
    )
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
