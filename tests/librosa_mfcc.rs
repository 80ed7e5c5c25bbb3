//! recell's MFCC against librosa's on real speech. The golden files come from
//! `training/recell_train/golden_mfcc.py` (librosa 0.11, see
//! tests/data/librosa/provenance.json); this test needs no Python.

use std::path::Path;
use std::sync::Arc;

use recell::array::Matrix;
use recell::audio::{MfccConfig, MfccPlan, StreamResampler, mfcc_matrix, read_wav};

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

struct Agreement {
    min_correlation: f64,
    max_abs_diff: f64,
}

fn compare(wav: &str, golden: &str) -> Agreement {
    let pcm = read_wav(Path::new(wav)).unwrap();
    let ours = mfcc_matrix(
        &pcm,
        Arc::new(MfccPlan::new(MfccConfig::default()).unwrap()),
    )
    .unwrap();
    let theirs = Matrix::read_npy(Path::new(golden)).unwrap();
    // librosa adds one frame centred on the very end of the recording, which
    // needs audio past the end; every other frame must line up.
    assert_eq!(ours.rows() + 1, theirs.rows(), "{wav}");
    assert_eq!(ours.cols(), theirs.cols());
    let mut agreement = Agreement {
        min_correlation: f64::INFINITY,
        max_abs_diff: 0.0,
    };
    for c in 0..ours.cols() {
        let a: Vec<f64> = ours.column(c).map(f64::from).collect();
        let b: Vec<f64> = theirs.column(c).take(ours.rows()).map(f64::from).collect();
        let r = correlation(&a, &b);
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        println!("{wav} coefficient {c:2}: r = {r:.6}, max |diff| = {diff:.4}");
        agreement.min_correlation = agreement.min_correlation.min(r);
        agreement.max_abs_diff = agreement.max_abs_diff.max(diff);
    }
    println!(
        "{wav}: lowest correlation {:.8}, largest difference {:.5}",
        agreement.min_correlation, agreement.max_abs_diff
    );
    agreement
}

#[test]
fn matches_librosa_on_the_same_24k_samples() {
    for name in ["bobby", "mary"] {
        let agreement = compare(
            &format!("tests/data/speech/{name}_24k_f32.wav"),
            &format!("tests/data/librosa/{name}_mfcc.npy"),
        );
        assert!(agreement.min_correlation > 0.999999, "{name}");
        assert!(agreement.max_abs_diff < 0.01, "{name}");
    }
}

/// Through our resampler, 48 kHz speech becomes soxr's 24 kHz samples (the
/// ones librosa's MFCC is given above), 40 samples (1.7 ms) later: the delay
/// our causal downsampler leaves in (src/audio/resample.rs). What differs is
/// the filters' roll-off near 12 kHz, far above the MFCC's 8 kHz.
#[test]
fn our_48k_resampling_is_soxrs_a_filter_delay_later() {
    const LAG: usize = 40;
    for name in ["bobby", "mary"] {
        let input = read_wav(Path::new(&format!("tests/data/speech/{name}.wav"))).unwrap();
        let soxr = read_wav(Path::new(&format!("tests/data/speech/{name}_24k_f32.wav"))).unwrap();
        let mut resampler = StreamResampler::new(input.sample_rate, 24000).unwrap();
        let mut ours = Vec::new();
        resampler.push(&input.samples, &mut ours);
        resampler.finish(&mut ours);
        // We emit floor(n / 2) samples, soxr rounds up.
        assert_eq!(ours.len(), input.samples.len() / 2, "{name}");
        assert!(soxr.samples.len() - ours.len() <= 1, "{name}");
        let pairs = ours[LAG..].iter().zip(&soxr.samples);
        let (error, energy) = pairs.fold((0.0, 0.0), |(error, energy), (&a, &b)| {
            let (a, b) = (f64::from(a), f64::from(b));
            (error + (a - b).powi(2), energy + b * b)
        });
        let error_db = 10.0 * (error / energy).log10();
        println!("{name}: our samples {LAG} later against soxr's: error {error_db:.1} dB");
        assert!(error_db < -30.0, "{name}: {error_db:.1} dB");
    }
}
