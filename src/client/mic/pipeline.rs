//! The capture thread's work between the callback's ring and the socket:
//! device audio in, resampled to the rate sent (the server's streaming
//! resampler), cut into 20 ms chunks, each with the moment its sound
//! reached the microphone, and optionally recorded as a WAV file exactly as
//! sent.

use std::path::PathBuf;
use std::time::Instant;

use tokio::sync::mpsc;

use super::callback::{CaptureMark, Rings};
use super::{CHUNK, CaptureSummary, MicError, MicOptions};
use crate::audio::StreamResampler;
use crate::client::stream::LiveChunk;

/// Device audio in, chunks at the send rate out (and into the recording).
pub(super) struct SendPipeline {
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
    pub(super) fn new(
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

    pub(super) fn receiver_gone(&self) -> bool {
        self.receiver_gone
    }

    /// Takes what the ring holds (never past `limit` device frames in all)
    /// and sends every whole chunk; true once the limit is reached.
    pub(super) fn drain(
        &mut self,
        rings: &mut Rings,
        limit: Option<u64>,
    ) -> Result<bool, MicError> {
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
    pub(super) fn finish(mut self, dropped_frames: u64) -> Result<CaptureSummary, MicError> {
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
