//! WAV files: 8-, 16-, 24- and 32-bit integer and 32-bit float PCM with any
//! channel count, read with hound and mixed down to mono `f32` in [-1, 1].

use std::path::Path;

use hound::{SampleFormat, WavReader};

use crate::error::FileError;

/// Mono audio at its own sample rate.
#[derive(Debug, Clone, PartialEq)]
pub struct Pcm {
    pub sample_rate: u32,
    pub samples: Vec<f32>,
}

impl Pcm {
    pub fn duration_seconds(&self) -> f64 {
        self.samples.len() as f64 / self.sample_rate as f64
    }
}

/// Reads a WAV file and mixes its channels down to mono.
pub fn read_wav(path: &Path) -> Result<Pcm, FileError> {
    let not_wav = |e: hound::Error| {
        FileError::invalid(
            path,
            format!(
                "cannot read this WAV file (recell reads 8/16/24/32-bit integer and 32-bit float PCM): {e}"
            ),
        )
    };
    let reader = WavReader::open(path).map_err(|e| match e {
        hound::Error::IoError(io) if io.kind() == std::io::ErrorKind::NotFound => {
            FileError::io(path, io)
        }
        other => not_wav(other),
    })?;
    let spec = reader.spec();
    let interleaved: Vec<f32> = match (spec.sample_format, spec.bits_per_sample) {
        (SampleFormat::Float, 32) => reader
            .into_samples::<f32>()
            .collect::<Result<_, _>>()
            .map_err(not_wav)?,
        (SampleFormat::Int, bits @ 1..=32) => {
            let scale = 1.0 / (1u64 << (bits - 1)) as f32;
            reader
                .into_samples::<i32>()
                .map(|s| s.map(|v| v as f32 * scale))
                .collect::<Result<_, _>>()
                .map_err(not_wav)?
        }
        (format, bits) => {
            let kind = if format == SampleFormat::Float {
                "float"
            } else {
                "integer"
            };
            return Err(FileError::invalid(
                path,
                format!(
                    "{bits}-bit {kind} samples are not supported (use 8/16/24/32-bit integer or 32-bit float PCM)"
                ),
            ));
        }
    };
    if interleaved.is_empty() {
        return Err(FileError::invalid(path, "the file holds no audio samples"));
    }
    if let Some(index) = interleaved.iter().position(|s| !s.is_finite()) {
        return Err(FileError::invalid(
            path,
            format!("sample {index} is not a finite number"),
        ));
    }
    Ok(Pcm {
        sample_rate: spec.sample_rate,
        samples: mix_to_mono(interleaved, spec.channels as usize),
    })
}

/// Averages interleaved frames of `channels` samples into one sample each;
/// a trailing partial frame is dropped. Mono passes through as it is.
pub fn mix_to_mono(interleaved: Vec<f32>, channels: usize) -> Vec<f32> {
    if channels <= 1 {
        return interleaved;
    }
    let scale = 1.0 / channels as f32;
    interleaved
        .chunks_exact(channels)
        .map(|frame| frame.iter().sum::<f32>() * scale)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use hound::{WavSpec, WavWriter};

    fn write(path: &Path, channels: u16, bits: u16, format: SampleFormat, frames: &[[f64; 2]]) {
        let spec = WavSpec {
            channels,
            sample_rate: 16000,
            bits_per_sample: bits,
            sample_format: format,
        };
        let mut w = WavWriter::create(path, spec).unwrap();
        for frame in frames {
            for &x in &frame[..channels as usize] {
                match format {
                    SampleFormat::Float => w.write_sample(x as f32).unwrap(),
                    SampleFormat::Int => {
                        let full = (1i64 << (bits - 1)) as f64;
                        let v = (x * full).round().clamp(-full, full - 1.0) as i32;
                        match bits {
                            8 => w.write_sample(v as i8).unwrap(),
                            16 => w.write_sample(v as i16).unwrap(),
                            _ => w.write_sample(v).unwrap(),
                        }
                    }
                }
            }
        }
        w.finalize().unwrap();
    }

    #[test]
    fn every_supported_format_reads_to_the_same_mono_signal() {
        let dir = tempfile::tempdir().unwrap();
        let frames = [[0.5, -0.25], [-1.0, 1.0], [0.25, 0.25]];
        for (bits, format, tolerance) in [
            (8, SampleFormat::Int, 1.0 / 128.0),
            (16, SampleFormat::Int, 1e-4),
            (24, SampleFormat::Int, 1e-6),
            (32, SampleFormat::Int, 1e-7),
            (32, SampleFormat::Float, 0.0),
        ] {
            for channels in [1, 2] {
                let path = dir.path().join(format!("{bits}-{channels}.wav"));
                write(&path, channels, bits, format, &frames);
                let pcm = read_wav(&path).unwrap();
                assert_eq!(pcm.sample_rate, 16000);
                let expected: Vec<f64> = frames
                    .iter()
                    .map(|f| f[..channels as usize].iter().sum::<f64>() / channels as f64)
                    .collect();
                for (got, want) in pcm.samples.iter().zip(&expected) {
                    assert!(
                        (*got as f64 - want).abs() <= tolerance,
                        "{bits}-bit {channels}ch: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn empty_and_corrupt_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.wav");
        write(&empty, 1, 16, SampleFormat::Int, &[]);
        let err = read_wav(&empty).unwrap_err().to_string();
        assert!(
            err.contains("empty.wav") && err.contains("no audio samples"),
            "{err}"
        );

        let corrupt = dir.path().join("corrupt.wav");
        std::fs::write(&corrupt, b"RIFF\x10\x00\x00\x00WAVEjunkjunk").unwrap();
        let err = read_wav(&corrupt).unwrap_err().to_string();
        assert!(
            err.contains("corrupt.wav") && err.contains("cannot read this WAV file"),
            "{err}"
        );
    }

    #[test]
    fn non_finite_float_samples_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.wav");
        write(
            &path,
            1,
            32,
            SampleFormat::Float,
            &[[0.0, 0.0], [f64::NAN, 0.0]],
        );
        let err = read_wav(&path).unwrap_err().to_string();
        assert!(err.contains("sample 1 is not a finite number"), "{err}");
    }
}
