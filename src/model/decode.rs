//! From decoder outputs to a smooth pose stream, one frame at a time, exactly
//! as training's reference generation does it over a whole clip:
//!
//! - [`OverlapAverage`]: latent t decodes to the poses of frames t, t+1, t+2;
//!   each frame's pose is the mean of the decodings that cover it (three
//!   inside the clip, fewer at its ends). Frame t is final once latent t is in.
//! - [`SmoothingStream`]: a Savitzky–Golay filter along time, the ends
//!   extended with their edge frames (scipy's `mode="nearest"`): centred, or
//!   reading fewer frames ahead for less latency (`lookahead`, down to a
//!   causal filter); frame t is final once frame t + lookahead is in, or the
//!   stream has ended.
//!
//! Sums are taken in double precision and each stage's result is rounded to
//! float32, where numpy and scipy round it in the reference.

use std::collections::VecDeque;

use super::bundle::Smoothing;

/// Streaming mean of the three overlapping decodings of each frame.
#[derive(Debug, Clone)]
pub struct OverlapAverage {
    width: usize,
    /// Sums and counts of the frames that latents so far have reached and
    /// that are not yet final: frames t+1 and t+2 after latent t.
    open: VecDeque<(Vec<f64>, u32)>,
}

impl OverlapAverage {
    pub fn new(width: usize) -> Self {
        Self {
            width,
            open: VecDeque::new(),
        }
    }

    /// Adds the decoding of the next latent (`poses_per_latent` × width
    /// values) and returns the frame it completes.
    pub fn push(&mut self, decoded: &[f32]) -> Vec<f32> {
        let poses = decoded.len() / self.width;
        while self.open.len() < poses {
            self.open.push_back((vec![0.0; self.width], 0));
        }
        for (pose, (sum, count)) in decoded.chunks_exact(self.width).zip(&mut self.open) {
            for (s, &v) in sum.iter_mut().zip(pose) {
                *s += v as f64;
            }
            *count += 1;
        }
        let (sum, count) = self.open.pop_front().expect("a latent covers a frame");
        mean(&sum, count)
    }

    /// The frames after the last latent's first, in order.
    pub fn finish(&mut self) -> Vec<Vec<f32>> {
        self.open
            .drain(..)
            .map(|(sum, count)| mean(&sum, count))
            .collect()
    }
}

fn mean(sum: &[f64], count: u32) -> Vec<f32> {
    sum.iter().map(|&s| (s / count as f64) as f32).collect()
}

/// The Savitzky–Golay smoothing weights of a window and polynomial order,
/// for the sample `lookahead` samples before the window's end: the
/// least-squares polynomial through the window, evaluated there, as a
/// weighted sum of the window's samples (`lookahead` = window / 2: the
/// centred filter; 0: the causal one, evaluated at the newest sample).
pub fn savitzky_golay_weights(window: usize, order: usize, lookahead: usize) -> Vec<f64> {
    assert!(
        window % 2 == 1 && order < window && lookahead < window,
        "odd window above the order and the lookahead"
    );
    let behind = (window - 1 - lookahead) as f64;
    let terms = order + 1;
    // Normal equations (AᵀA) c = e₀, with A[j][k] = (j - behind)^k; the
    // weight of sample j is then Σ_k c_k (j - behind)^k.
    let power = |x: f64, k: usize| x.powi(k as i32);
    let mut system = vec![vec![0.0; terms + 1]; terms];
    for (row, equation) in system.iter_mut().enumerate() {
        for (col, cell) in equation.iter_mut().take(terms).enumerate() {
            *cell = (0..window)
                .map(|j| power(j as f64 - behind, row + col))
                .sum();
        }
        equation[terms] = if row == 0 { 1.0 } else { 0.0 };
    }
    let solution = solve(system);
    (0..window)
        .map(|j| {
            (0..terms)
                .map(|k| solution[k] * power(j as f64 - behind, k))
                .sum()
        })
        .collect()
}

/// Gauss–Jordan elimination with partial pivoting on an augmented matrix.
fn solve(mut system: Vec<Vec<f64>>) -> Vec<f64> {
    let n = system.len();
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&a, &b| system[a][col].abs().total_cmp(&system[b][col].abs()))
            .expect("rows remain");
        system.swap(col, pivot);
        let lead = system[col][col];
        for value in system[col].iter_mut() {
            *value /= lead;
        }
        let pivot_row = system[col].clone();
        for (row, equation) in system.iter_mut().enumerate() {
            if row != col {
                let factor = equation[col];
                for (value, p) in equation.iter_mut().zip(&pivot_row) {
                    *value -= factor * p;
                }
            }
        }
    }
    system.iter().map(|row| row[n]).collect()
}

/// A Savitzky–Golay filter applied to frames as they arrive.
#[derive(Debug, Clone)]
pub struct SmoothingStream {
    weights: Vec<f64>,
    /// Frames the filter reads after the one it smooths.
    lookahead: usize,
    /// Frames from max(0, next - behind) up to the newest.
    recent: VecDeque<Vec<f32>>,
    /// Index of the frame at the front of `recent`.
    first: usize,
    /// Index of the next frame to emit.
    next: usize,
}

impl SmoothingStream {
    pub fn new(smoothing: &Smoothing) -> Self {
        Self {
            weights: savitzky_golay_weights(smoothing.window, smoothing.order, smoothing.lookahead),
            lookahead: smoothing.lookahead,
            recent: VecDeque::new(),
            first: 0,
            next: 0,
        }
    }

    /// Frames the filter reads before the one it smooths.
    fn behind(&self) -> usize {
        self.weights.len() - 1 - self.lookahead
    }

    /// Frames the filter holds back: a frame is final this many frames later.
    pub fn delay(&self) -> usize {
        self.lookahead
    }

    /// Adds the next frame; returns the smoothed frame it completes, if any.
    pub fn push(&mut self, frame: Vec<f32>) -> Option<Vec<f32>> {
        self.recent.push_back(frame);
        let received = self.first + self.recent.len();
        (self.next + self.lookahead < received).then(|| self.emit(received))
    }

    /// Ends the stream: the remaining frames, the last frame repeated past
    /// the end.
    pub fn finish(&mut self) -> Vec<Vec<f32>> {
        let received = self.first + self.recent.len();
        let mut out = Vec::new();
        while self.next < received {
            out.push(self.emit(received));
        }
        out
    }

    /// Smooths frame `next`, indices clamped to 0 .. received - 1.
    fn emit(&mut self, received: usize) -> Vec<f32> {
        let (behind, ahead) = (self.behind() as isize, self.lookahead as isize);
        let width = self.recent[0].len();
        let mut sum = vec![0.0f64; width];
        for (offset, &weight) in (-behind..=ahead).zip(&self.weights) {
            let index = (self.next as isize + offset).clamp(0, received as isize - 1) as usize;
            let frame = &self.recent[index - self.first];
            for (s, &v) in sum.iter_mut().zip(frame) {
                *s += weight * v as f64;
            }
        }
        self.next += 1;
        while self.first + self.behind() < self.next && self.recent.len() > 1 {
            self.recent.pop_front();
            self.first += 1;
        }
        sum.into_iter().map(|s| s as f32).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn smoothing(lookahead: usize) -> Smoothing {
        Smoothing {
            window: 9,
            order: 3,
            lookahead,
        }
    }

    #[test]
    fn weights_are_the_textbook_nine_point_cubic() {
        let weights = savitzky_golay_weights(9, 3, 4);
        let textbook = [-21.0, 14.0, 39.0, 54.0, 59.0, 54.0, 39.0, 14.0, -21.0];
        for (w, t) in weights.iter().zip(textbook) {
            assert!((w - t / 231.0).abs() < 1e-12, "{weights:?}");
        }
    }

    #[test]
    fn polynomials_up_to_the_order_pass_unchanged_whatever_the_lookahead() {
        for lookahead in 0..=4 {
            let mut stream = SmoothingStream::new(&smoothing(lookahead));
            assert_eq!(stream.delay(), lookahead);
            let cubic = |t: f64| (0.5 + 0.1 * t - 0.01 * t * t + 0.001 * t * t * t) as f32;
            let mut out = Vec::new();
            for t in 0..40 {
                let smoothed = stream.push(vec![cubic(t as f64)]);
                // Frame t - lookahead is final as frame t comes in.
                assert_eq!(
                    smoothed.is_some(),
                    t >= lookahead,
                    "lookahead {lookahead}, frame {t}"
                );
                out.extend(smoothed);
            }
            out.extend(stream.finish());
            assert_eq!(out.len(), 40);
            // Away from the edges (which are extended flat) the cubic is exact.
            let behind = 8 - lookahead;
            for (t, frame) in out.iter().enumerate().take(40 - lookahead).skip(behind) {
                let error = (frame[0] - cubic(t as f64)).abs();
                assert!(
                    error < 1e-5,
                    "lookahead {lookahead}, frame {t}: off by {error}"
                );
            }
        }
    }

    /// scipy.signal.savgol_filter(x, 9, 3, mode="nearest") by its definition
    /// (and its one-sided variant): the signal padded with its edge values,
    /// then the weights applied.
    fn whole_signal(x: &[f32], lookahead: usize) -> Vec<f32> {
        let weights = savitzky_golay_weights(9, 3, lookahead);
        let (behind, ahead) = (8 - lookahead as isize, lookahead as isize);
        let n = x.len() as isize;
        (0..n)
            .map(|t| {
                let sum: f64 = (-behind..=ahead)
                    .zip(&weights)
                    .map(|(o, w)| w * x[(t + o).clamp(0, n - 1) as usize] as f64)
                    .sum();
                sum as f32
            })
            .collect()
    }

    proptest! {
        #[test]
        fn streaming_equals_the_whole_signal(
            x in prop::collection::vec(-1.0f32..1.0, 1..40),
            lookahead in 0usize..=4,
        ) {
            let mut stream = SmoothingStream::new(&smoothing(lookahead));
            let mut out: Vec<f32> = Vec::new();
            for &v in &x {
                out.extend(stream.push(vec![v]).map(|f| f[0]));
            }
            out.extend(stream.finish().into_iter().map(|f| f[0]));
            prop_assert_eq!(out, whole_signal(&x, lookahead));
        }
    }

    #[test]
    fn overlap_average_counts_the_decodings_that_cover_each_frame() {
        // Three latents, width 1: decodings [a0 a1 a2] for frames t..t+2.
        let mut average = OverlapAverage::new(1);
        let mut frames = vec![average.push(&[1.0, 2.0, 3.0])];
        frames.push(average.push(&[4.0, 5.0, 6.0]));
        frames.push(average.push(&[7.0, 8.0, 9.0]));
        frames.extend(average.finish());
        let means: Vec<f32> = frames.into_iter().map(|f| f[0]).collect();
        assert_eq!(means, [1.0, 3.0, 5.0, 7.0, 9.0]);
    }
}
