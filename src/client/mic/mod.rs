//! The microphone of `recell stream --mic` (cargo feature `mic`, so that the
//! server build needs no sound libraries). This module finds the input
//! device, opens it with cpal once told to start, and runs the capture
//! thread, which owns the stream. [`callback`] is what runs in the audio
//! callback (frames mixed to mono into a lock-free ring, with capture
//! timestamps: no lock, allocation or blocking call there); [`pipeline`] is
//! what the capture thread makes of them (resampled 20 ms chunks, each with
//! the moment its sound reached the microphone, for the async side, and a
//! WAV recording of exactly what is sent).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use cpal::traits::{DeviceTrait, HostTrait, StreamTrait};
use cpal::{FromSample, SampleFormat, SizedSample};
use tokio::sync::mpsc;

use super::stream::LiveChunk;
use crate::audio::{AudioError, StreamResampler};
use callback::{RingInput, Rings};
use pipeline::SendPipeline;

mod callback;
mod pipeline;

/// What to capture and how to send it.
#[derive(Debug, Clone)]
pub struct MicOptions {
    /// A device id as `recell stream --list-devices` prints it
    /// (`host:device`, any host), or the id or name of a device of the
    /// default host; `None`: the default input device.
    pub device: Option<String>,
    /// Rate of the audio sent to the server, Hz.
    pub send_rate: u32,
    /// Stop after this much captured audio; `None`: until stopped.
    pub duration: Option<Duration>,
    /// Write the audio sent (mono, float, at the send rate) here.
    pub record: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum MicError {
    #[error(
        "no input device {wanted:?}; the default host's input devices are: {available} \
         (another host's devices by their full id, e.g. alsa:hw:0,0)"
    )]
    NoSuchDevice { wanted: String, available: String },
    #[error("no default input device (is a sound server such as PulseAudio running?)")]
    NoDefaultDevice,
    #[error("{context}: {source}")]
    Device {
        context: String,
        #[source]
        source: cpal::Error,
    },
    #[error(transparent)]
    Audio(#[from] AudioError),
    #[error("recording to {path}: {source}")]
    Record {
        path: PathBuf,
        #[source]
        source: hound::Error,
    },
    #[error("the input stream failed: {0}")]
    Stream(String),
}

fn device_error(context: impl Into<String>) -> impl FnOnce(cpal::Error) -> MicError {
    move |source| MicError::Device {
        context: context.into(),
        source,
    }
}

/// An input device, as `--list-devices` shows it.
#[derive(Debug, Clone)]
pub struct DeviceListing {
    /// What `--device` takes: `host:device`.
    pub id: String,
    pub name: String,
    /// Its default configuration, e.g. `1 ch, 48000 Hz, i16`.
    pub config: String,
    pub is_default: bool,
}

/// The input devices of the default host (PulseAudio where it runs, else
/// ALSA) that can be opened. Other hosts' devices are reached by their full
/// id; listing them here would also fill the terminal with ALSA's probing
/// messages for every plugin that is not set up.
pub fn input_devices() -> Result<Vec<DeviceListing>, MicError> {
    let host = cpal::default_host();
    let default_id = host
        .default_input_device()
        .and_then(|device| device.id().ok());
    let devices = host.input_devices().map_err(device_error(format!(
        "listing the devices of {}",
        host.id()
    )))?;
    Ok(devices
        .filter_map(|device| {
            let id = device.id().ok()?;
            // A device without a default configuration cannot be opened.
            let config = device.default_input_config().ok()?;
            Some(DeviceListing {
                is_default: default_id.as_ref() == Some(&id),
                name: device.description().map_or_else(
                    |_| id.id().to_string(),
                    |description| description.name().to_string(),
                ),
                config: format!(
                    "{} ch, {} Hz, {}",
                    config.channels(),
                    config.sample_rate(),
                    config.sample_format()
                ),
                id: id.to_string(),
            })
        })
        .collect())
}

/// The device `--device` names: a full `host:device` id (any host), else a
/// device of the default host whose id or name equals it.
fn find_device(wanted: Option<&str>) -> Result<cpal::Device, MicError> {
    let host = cpal::default_host();
    let Some(wanted) = wanted else {
        return host.default_input_device().ok_or(MicError::NoDefaultDevice);
    };
    if let Ok(id) = wanted.parse::<cpal::DeviceId>()
        && let Some(device) = cpal::host_from_id(id.host())
            .ok()
            .and_then(|host| host.device_by_id(&id))
    {
        return Ok(device);
    }
    let named = |device: &cpal::Device| {
        device.id().is_ok_and(|id| id.id() == wanted)
            || device.description().is_ok_and(|d| d.name() == wanted)
    };
    if let Some(device) = host
        .input_devices()
        .ok()
        .and_then(|mut devices| devices.find(named))
    {
        return Ok(device);
    }
    let available = input_devices()?
        .iter()
        .map(|d| d.id.clone())
        .collect::<Vec<_>>()
        .join(", ");
    Err(MicError::NoSuchDevice {
        wanted: wanted.to_string(),
        available: if available.is_empty() {
            "none".into()
        } else {
            available
        },
    })
}

/// The input device to capture from, with the configuration it opens at.
#[derive(Debug, Clone)]
pub struct Chosen {
    pub device: String,
    pub sample_rate: u32,
    pub channels: u16,
    pub sample_format: SampleFormat,
}

/// What the capture did, once it has stopped.
#[derive(Debug, Clone, Copy)]
pub struct CaptureSummary {
    /// Seconds of device audio captured.
    pub seconds: f64,
    /// Samples sent, at the send rate.
    pub samples_sent: u64,
    /// Device frames lost because the ring was full (the capture thread fell
    /// behind, e.g. because the server did not take the audio).
    pub dropped_frames: u64,
}

/// A device found whose capture starts on [`Capture::starter`]'s word; its
/// chunks go to the receiver [`start`] returns.
pub struct Capture {
    pub chosen: Chosen,
    stop: Arc<AtomicBool>,
    go: std::sync::mpsc::Sender<Started>,
    thread: JoinHandle<Result<CaptureSummary, MicError>>,
}

/// Starts a capture (from any thread, e.g. once the server is ready, so that
/// nothing captured waits for the connection).
#[derive(Debug, Clone)]
pub struct Starter(std::sync::mpsc::Sender<Started>);

/// Told once the device's stream runs; dropped unsent if it failed to open.
type Started = std::sync::mpsc::Sender<()>;

impl Starter {
    /// Opens the device and starts its stream; returns once it runs: true,
    /// or false when it failed (the error is [`Capture::finish`]'s) or the
    /// capture has already ended.
    pub fn start(&self) -> bool {
        let (started, running) = std::sync::mpsc::channel();
        self.0.send(started).is_ok() && running.recv().is_ok()
    }
}

/// Asks a capture to stop (from any thread, e.g. a Ctrl-C handler).
#[derive(Debug, Clone)]
pub struct Stopper(Arc<AtomicBool>);

impl Stopper {
    pub fn stop(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

impl Capture {
    pub fn stopper(&self) -> Stopper {
        Stopper(self.stop.clone())
    }

    pub fn starter(&self) -> Starter {
        Starter(self.go.clone())
    }

    /// Waits for the capture thread: it ends once stopped, once the
    /// duration is captured, once the receiver is gone, or, never started,
    /// once every starter is gone.
    pub fn finish(self) -> Result<CaptureSummary, MicError> {
        drop(self.go);
        join(self.thread)
    }
}

/// The capture thread's result; a panic there is an error here.
fn join(thread: JoinHandle<Result<CaptureSummary, MicError>>) -> Result<CaptureSummary, MicError> {
    thread
        .join()
        .unwrap_or_else(|_| Err(MicError::Stream("the capture thread panicked".into())))
}

/// Length of the chunks sent.
const CHUNK: Duration = Duration::from_millis(20);
/// How long the ring holds, so the capture thread may stall that long
/// without a frame lost.
const RING_SECONDS: u32 = 2;
/// How often the capture thread drains the ring: the callback cannot wake
/// it without a system call, so it looks at a period well under a chunk.
const POLL: Duration = Duration::from_millis(5);
/// Chunks that may wait for the socket before the capture thread blocks
/// (and, after RING_SECONDS more, frames are dropped and counted).
const CHUNK_QUEUE: usize = 50;

/// Finds the device; returns once it is found (or not). The device opens
/// and the capture begins when a [`Starter`] says so.
pub fn start(options: MicOptions) -> Result<(Capture, mpsc::Receiver<LiveChunk>), MicError> {
    // Fail on a bad rate before any device is touched.
    StreamResampler::new(options.send_rate, options.send_rate)?;
    let (chunks_out, chunks) = mpsc::channel(CHUNK_QUEUE);
    let (chosen_out, chosen) = std::sync::mpsc::channel();
    let (go, go_in) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let thread = {
        let stop = stop.clone();
        let signals = Signals {
            chosen: chosen_out,
            go: go_in,
        };
        std::thread::Builder::new()
            .name("recell-mic".into())
            .spawn(move || capture(options, chunks_out, signals, &stop))
            .map_err(|e| MicError::Stream(format!("starting the capture thread: {e}")))?
    };
    match chosen.recv() {
        Ok(chosen) => Ok((
            Capture {
                chosen,
                stop,
                go,
                thread,
            },
            chunks,
        )),
        // The thread ended before it opened the device: its result says why.
        Err(_) => Err(join(thread)
            .err()
            .unwrap_or_else(|| MicError::Stream("the device did not open".into()))),
    }
}

/// How the capture thread hears from [`start`] and its [`Capture`].
struct Signals {
    /// The device is open.
    chosen: std::sync::mpsc::Sender<Chosen>,
    /// Start capturing (closed: never).
    go: std::sync::mpsc::Receiver<Started>,
}

/// The capture thread: finds the device, opens it when told to, then
/// drains, resamples, chunks and sends until told to stop.
fn capture(
    options: MicOptions,
    chunks: mpsc::Sender<LiveChunk>,
    signals: Signals,
    stop: &AtomicBool,
) -> Result<CaptureSummary, MicError> {
    let found = find_input(options.device.as_deref())?;
    let device_rate = found.chosen.sample_rate;
    let mut pipeline = SendPipeline::new(&options, device_rate, chunks)?;
    // The caller waits for this; if it is gone, so is the stream.
    let _ = signals.chosen.send(found.chosen.clone());
    let Ok(started) = signals.go.recv() else {
        // Never started (the session failed first): nothing captured.
        return pipeline.finish(0);
    };
    let mut input = open_input(found)?;
    let _ = started.send(());
    let limit = options
        .duration
        .map(|d| (d.as_secs_f64() * device_rate as f64).round() as u64);
    let failure = loop {
        let reached = pipeline.drain(&mut input.rings, limit)?;
        if let Ok(failure) = input.failures.try_recv() {
            break Some(failure);
        }
        if reached || stop.load(Ordering::Relaxed) || pipeline.receiver_gone() {
            break None;
        }
        if input.rings.frames.is_empty() {
            std::thread::sleep(POLL);
        }
    };
    drop(input.stream);
    pipeline.drain(&mut input.rings, limit)?;
    let summary = pipeline.finish(input.dropped.load(Ordering::Relaxed))?;
    match failure {
        Some(failure) => Err(MicError::Stream(failure)),
        None => Ok(summary),
    }
}

/// A running input stream and what the capture thread reads of it.
struct Input {
    stream: cpal::Stream,
    rings: Rings,
    /// Frames the callback found no room for.
    dropped: Arc<AtomicU64>,
    /// Errors cpal reported on the stream.
    failures: std::sync::mpsc::Receiver<String>,
}

/// A device found, with the configuration it opens at.
struct Found {
    device: cpal::Device,
    config: cpal::SupportedStreamConfig,
    chosen: Chosen,
}

/// Finds the device and reads its default configuration.
fn find_input(wanted: Option<&str>) -> Result<Found, MicError> {
    let device = find_device(wanted)?;
    let name = device
        .id()
        .map_or_else(|_| device.to_string(), |id| id.to_string());
    let config = device
        .default_input_config()
        .map_err(device_error(format!("reading the configuration of {name}")))?;
    let chosen = Chosen {
        device: name,
        sample_rate: config.sample_rate(),
        channels: config.channels(),
        sample_format: config.sample_format(),
    };
    Ok(Found {
        device,
        config,
        chosen,
    })
}

/// Opens the device's input stream and starts it. Only now: a stream
/// opened paused may still gather what the device hears (PulseAudio's
/// does) and hand it all over when started.
fn open_input(found: Found) -> Result<Input, MicError> {
    let Found {
        device,
        config,
        chosen,
    } = found;
    let dropped = Arc::new(AtomicU64::new(0));
    let ring_frames = (config.sample_rate() * RING_SECONDS) as usize;
    let (ring_in, rings) = callback::rings(ring_frames, dropped.clone());
    let (failures_out, failures) = std::sync::mpsc::channel();
    let stream = open_stream(&device, &config, ring_in, failures_out)
        .map_err(device_error(format!("opening {}", chosen.device)))?;
    stream
        .play()
        .map_err(device_error(format!("starting {}", chosen.device)))?;
    Ok(Input {
        stream,
        rings,
        dropped,
        failures,
    })
}

/// Builds the input stream for the device's sample format.
fn open_stream(
    device: &cpal::Device,
    config: &cpal::SupportedStreamConfig,
    ring: RingInput,
    failures: std::sync::mpsc::Sender<String>,
) -> Result<cpal::Stream, cpal::Error> {
    fn build<T>(
        device: &cpal::Device,
        config: &cpal::SupportedStreamConfig,
        mut ring: RingInput,
        failures: std::sync::mpsc::Sender<String>,
    ) -> Result<cpal::Stream, cpal::Error>
    where
        T: SizedSample,
        f32: FromSample<T>,
    {
        let channels = config.channels() as usize;
        device.build_input_stream::<T, _, _>(
            config.config(),
            move |data, info| ring.push(data, channels, info),
            move |error| {
                let _ = failures.send(error.to_string());
            },
            None,
        )
    }
    // Each arm moves the ring and counters; only one runs.
    match config.sample_format() {
        SampleFormat::F32 => build::<f32>(device, config, ring, failures),
        SampleFormat::I16 => build::<i16>(device, config, ring, failures),
        SampleFormat::I32 => build::<i32>(device, config, ring, failures),
        SampleFormat::U16 => build::<u16>(device, config, ring, failures),
        SampleFormat::U8 => build::<u8>(device, config, ring, failures),
        SampleFormat::F64 => build::<f64>(device, config, ring, failures),
        other => Err(cpal::Error::with_message(
            cpal::ErrorKind::UnsupportedConfig,
            format!("{other} samples are not read by recell"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_send_rate_is_refused_before_any_device_is_opened() {
        let options = MicOptions {
            device: Some("no such device".into()),
            send_rate: 1000,
            duration: None,
            record: None,
        };
        assert!(matches!(
            start(options),
            Err(MicError::Audio(AudioError::SampleRate(1000)))
        ));
    }
}
