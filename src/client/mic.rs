//! The microphone of `recell stream --mic` (cargo feature `mic`, so that the
//! server build needs no sound libraries). cpal opens the input device; its
//! audio callback only mixes each frame to mono and pushes it into a
//! lock-free ring (rtrb), and notes in a second one when its first frame
//! was captured (cpal's capture timestamp): no lock, allocation or blocking
//! call there. A capture thread, which owns the cpal stream, drains the
//! ring, resamples to the rate sent with rubato (the same streaming
//! resampler the server uses), cuts 20 ms chunks, each with the moment its
//! sound reached the microphone, and hands them to the async side; it can
//! also record exactly what it sends as a WAV file.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cpal::traits::{DeviceTrait, HostTrait, StreamTrait};
use cpal::{FromSample, Sample, SampleFormat, SizedSample};
use rtrb::{Consumer, Producer, RingBuffer};
use tokio::sync::mpsc;

use super::stream::LiveChunk;
use crate::audio::{AudioError, StreamResampler};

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
/// Capture notes the ring holds: the callback runs every few milliseconds
/// and the capture thread takes them every POLL; a note that finds no room
/// is skipped (the next one says as much).
const MARK_QUEUE: usize = 64;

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
    let (producer, ring) = RingBuffer::new((config.sample_rate() * RING_SECONDS) as usize);
    let (marks_out, marks) = RingBuffer::new(MARK_QUEUE);
    let dropped = Arc::new(AtomicU64::new(0));
    let (failures_out, failures) = std::sync::mpsc::channel();
    let ring_in = RingInput {
        ring: producer,
        marks: marks_out,
        pushed: 0,
        dropped: dropped.clone(),
    };
    let stream = open_stream(&device, &config, ring_in, failures_out)
        .map_err(device_error(format!("opening {}", chosen.device)))?;
    stream
        .play()
        .map_err(device_error(format!("starting {}", chosen.device)))?;
    Ok(Input {
        stream,
        rings: Rings {
            frames: ring,
            marks,
        },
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

/// The capture thread's ends of the callback's rings.
struct Rings {
    frames: Consumer<f32>,
    /// When the frames were captured, a note per callback.
    marks: Consumer<CaptureMark>,
}

/// When the ring's frame `frame` (counted from the first frame pushed) was
/// at the microphone.
#[derive(Debug, Clone, Copy)]
struct CaptureMark {
    frame: u64,
    at: Instant,
}

impl CaptureMark {
    /// When frame `frame` (fractional) was at the microphone, counting on
    /// from this note at the device's rate.
    fn instant_of(&self, frame: f64, rate: u32) -> Instant {
        let seconds = (frame - self.frame as f64) / rate as f64;
        let offset = Duration::from_secs_f64(seconds.abs());
        if seconds >= 0.0 {
            self.at + offset
        } else {
            self.at.checked_sub(offset).unwrap_or(self.at)
        }
    }
}

/// What the audio callback owns: the rings it fills.
struct RingInput {
    ring: Producer<f32>,
    marks: Producer<CaptureMark>,
    /// Frames pushed into the ring so far.
    pushed: u64,
    dropped: Arc<AtomicU64>,
}

impl RingInput {
    /// The audio callback's whole work: notes when the block's first frame
    /// was captured (before its frames, so the capture thread never reads a
    /// frame without its note), then pushes the frames.
    fn push<T>(&mut self, data: &[T], channels: usize, info: &cpal::InputCallbackInfo)
    where
        T: Sample,
        f32: FromSample<T>,
    {
        let stamp = info.timestamp();
        let age = stamp.callback.duration_since(stamp.capture);
        let now = Instant::now();
        let mark = CaptureMark {
            frame: self.pushed,
            at: now.checked_sub(age).unwrap_or(now),
        };
        // A full note ring only loses precision: the last note still holds.
        let _ = self.marks.push(mark);
        self.pushed += push_mono(data, channels, &mut self.ring, &self.dropped);
    }
}

/// Each frame mixed to mono (the mean of its channels, as WAV files are
/// read) and pushed into the ring; a frame that finds the ring full is
/// dropped and counted. Returns the frames pushed.
fn push_mono<T>(data: &[T], channels: usize, ring: &mut Producer<f32>, dropped: &AtomicU64) -> u64
where
    T: Sample,
    f32: FromSample<T>,
{
    let mut lost = 0;
    let mut pushed = 0;
    for frame in data.chunks_exact(channels) {
        let sum: f32 = frame.iter().map(|&s| f32::from_sample(s)).sum();
        if ring.push(sum / channels as f32).is_ok() {
            pushed += 1;
        } else {
            lost += 1;
        }
    }
    if lost > 0 {
        dropped.fetch_add(lost, Ordering::Relaxed);
    }
    pushed
}

/// Device audio in, chunks at the send rate out (and into the recording).
struct SendPipeline {
    resampler: Option<StreamResampler>,
    resampled: Vec<f32>,
    /// How far the resampled audio trails the device's, seconds.
    resampler_lag: f64,
    chunk_samples: usize,
    chunks: mpsc::Sender<LiveChunk>,
    receiver_gone: bool,
    recorder: Option<Recorder>,
    device_rate: u32,
    send_rate: u32,
    /// The newest capture note taken from the callback.
    mark: Option<CaptureMark>,
    captured: u64,
    sent: u64,
}

struct Recorder {
    path: PathBuf,
    writer: hound::WavWriter<std::io::BufWriter<std::fs::File>>,
}

impl SendPipeline {
    fn new(
        options: &MicOptions,
        device_rate: u32,
        chunks: mpsc::Sender<LiveChunk>,
    ) -> Result<Self, MicError> {
        let recorder = options
            .record
            .as_ref()
            .map(|path| {
                let spec = hound::WavSpec {
                    channels: 1,
                    sample_rate: options.send_rate,
                    bits_per_sample: 32,
                    sample_format: hound::SampleFormat::Float,
                };
                hound::WavWriter::create(path, spec)
                    .map(|writer| Recorder {
                        path: path.clone(),
                        writer,
                    })
                    .map_err(|source| MicError::Record {
                        path: path.clone(),
                        source,
                    })
            })
            .transpose()?;
        let resampler = StreamResampler::new(device_rate, options.send_rate)?;
        Ok(Self {
            resampler_lag: resampler.lag().as_secs_f64(),
            resampler: Some(resampler),
            resampled: Vec::new(),
            chunk_samples: (options.send_rate as f64 * CHUNK.as_secs_f64()).round() as usize,
            chunks,
            receiver_gone: false,
            recorder,
            device_rate,
            send_rate: options.send_rate,
            mark: None,
            captured: 0,
            sent: 0,
        })
    }

    fn receiver_gone(&self) -> bool {
        self.receiver_gone
    }

    /// Takes what the ring holds (never past `limit` device frames in all)
    /// and sends every whole chunk; true once the limit is reached.
    fn drain(&mut self, rings: &mut Rings, limit: Option<u64>) -> Result<bool, MicError> {
        let ring = &mut rings.frames;
        let room = limit.map_or(usize::MAX, |l| (l - self.captured) as usize);
        let take = ring.slots().min(room);
        // The notes of the frames taken were pushed before them.
        while let Ok(mark) = rings.marks.pop() {
            self.mark = Some(mark);
        }
        if take > 0 {
            let read = ring.read_chunk(take).expect("`take` slots are filled");
            let (first, second) = read.as_slices();
            let resampler = self.resampler.as_mut().expect("open until finish");
            resampler.push(first, &mut self.resampled);
            resampler.push(second, &mut self.resampled);
            read.commit_all();
            self.captured += take as u64;
        }
        self.send_chunks(false)?;
        Ok(limit.is_some_and(|l| self.captured >= l))
    }

    /// Sends every whole chunk resampled so far; with `all`, the last part too.
    fn send_chunks(&mut self, all: bool) -> Result<(), MicError> {
        let mut start = 0;
        while self.resampled.len() - start >= self.chunk_samples
            || (all && start < self.resampled.len())
        {
            let end = (start + self.chunk_samples).min(self.resampled.len());
            let samples = self.resampled[start..end].to_vec();
            start = end;
            self.record(&samples)?;
            let chunk = LiveChunk {
                heard_at: self.heard_at(self.sent),
                samples,
            };
            self.sent += chunk.samples.len() as u64;
            if !self.receiver_gone && self.chunks.blocking_send(chunk).is_err() {
                self.receiver_gone = true;
            }
        }
        self.resampled.drain(..start);
        Ok(())
    }

    /// When the sound of sent sample `sample` was at the microphone.
    fn heard_at(&self, sample: u64) -> Instant {
        let seconds = sample as f64 / self.send_rate as f64 - self.resampler_lag;
        // Every frame comes after its note, so there is one by now.
        self.mark.map_or_else(Instant::now, |mark| {
            mark.instant_of(seconds * self.device_rate as f64, self.device_rate)
        })
    }

    fn record(&mut self, chunk: &[f32]) -> Result<(), MicError> {
        let Some(recorder) = self.recorder.as_mut() else {
            return Ok(());
        };
        chunk
            .iter()
            .try_for_each(|&s| recorder.writer.write_sample(s))
            .map_err(|source| MicError::Record {
                path: recorder.path.clone(),
                source,
            })
    }

    /// Flushes the resampler's tail, sends it, closes the recording.
    fn finish(mut self, dropped_frames: u64) -> Result<CaptureSummary, MicError> {
        if let Some(resampler) = self.resampler.take() {
            resampler.finish(&mut self.resampled);
        }
        self.send_chunks(true)?;
        if let Some(recorder) = self.recorder.take() {
            recorder
                .writer
                .finalize()
                .map_err(|source| MicError::Record {
                    path: recorder.path,
                    source,
                })?;
        }
        Ok(CaptureSummary {
            seconds: self.captured as f64 / self.device_rate as f64,
            samples_sent: self.sent,
            dropped_frames,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_callback_mixes_to_mono_and_counts_what_a_full_ring_drops() {
        let (mut producer, mut consumer) = RingBuffer::new(3);
        let dropped = AtomicU64::new(0);
        // Four stereo frames of i16 into a ring of three.
        let data: [i16; 8] = [16384, 0, -16384, -16384, 32767, 32767, 0, 0];
        assert_eq!(push_mono(&data, 2, &mut producer, &dropped), 3);
        let mono: Vec<f32> = std::iter::from_fn(|| consumer.pop().ok()).collect();
        assert_eq!(mono, vec![0.25, -0.5, 32767.0 / 32768.0]);
        assert_eq!(dropped.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn a_capture_note_dates_the_frames_before_and_after_it_at_the_device_rate() {
        let at = Instant::now() + Duration::from_secs(10);
        let mark = CaptureMark { frame: 4800, at };
        assert_eq!(mark.instant_of(4800.0, 48000), at);
        assert_eq!(
            mark.instant_of(9600.0, 48000),
            at + Duration::from_millis(100)
        );
        assert_eq!(
            mark.instant_of(2400.0, 48000),
            at - Duration::from_millis(50)
        );
    }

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
