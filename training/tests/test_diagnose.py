"""The linear baseline and the band filters of `diagnose bands`, on signals whose answer is known."""

import numpy as np

from recell_train.diagnose import LinearBaseline, band_pass, explained_share
from recell_train.synth.motion import FPS


def clips(rng: np.random.Generator, count: int, frames: int = 1500) -> list[np.ndarray]:
    return [rng.standard_normal((frames, 4)) for _ in range(count)]


def lagged_target(mfcc: np.ndarray) -> np.ndarray:
    """A target that a window of +-15 frames determines: two columns, three frames before and five after."""
    return (0.7 * np.roll(mfcc[:, 0], 3) - 0.2 * np.roll(mfcc[:, 2], -5))[:, None]


def test_the_linear_baseline_predicts_a_target_its_window_determines():
    rng = np.random.default_rng(1)
    fitted, held_out = clips(rng, 4), clips(rng, 2)
    baseline = LinearBaseline(fitted, [lagged_target(m) for m in fitted])
    truth = [lagged_target(m)[10:-10] for m in held_out]  # away from the wrapped ends of np.roll
    predicted = [baseline.predict(m)[10:-10] for m in held_out]
    assert explained_share(truth, predicted) > 0.99


def test_the_linear_baseline_predicts_nothing_of_noise():
    rng = np.random.default_rng(2)
    fitted, held_out = clips(rng, 4), clips(rng, 2)
    baseline = LinearBaseline(fitted, [rng.standard_normal((len(m), 1)) for m in fitted])
    truth = [rng.standard_normal((len(m), 1)) for m in held_out]
    assert abs(explained_share(truth, [baseline.predict(m) for m in held_out])) < 0.05


def test_a_band_keeps_its_frequencies_and_drops_the_others():
    t = np.arange(3000) / FPS
    inside, outside = np.sin(2 * np.pi * 3.0 * t)[:, None], np.sin(2 * np.pi * 0.2 * t)[:, None]
    kept = band_pass(inside + outside, (2.0, 4.0))
    assert np.mean((kept - inside)[300:-300] ** 2) < 0.01 * np.mean(inside**2)
    assert np.mean(band_pass(inside, (0.0, 0.5))[300:-300] ** 2) < 0.01 * np.mean(inside**2)
