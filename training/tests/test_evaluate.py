"""The motion metrics of `recell_train.evaluate` on motion whose answer is known:
coupling of hand speed to the loudness envelope, frozen stretches, and the
talking detector on real recordings against their word transcripts."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile
from conftest import ROOT, frames_in_words

from recell_train.evaluate import FPS, coupling, frozen_seconds, talking
from recell_train.synth.corpus import level_db
from recell_train.synth.real import DEFAULT_REAL_SPEECH
from recell_train.voices import MONOLOGUES

SPEECH = ROOT / "tests" / "data" / "speech"
WRISTS = [0, 1]


def wrists_moving_with(speed: np.ndarray) -> np.ndarray:
    """(frames, 2, 3) positions of two wrists moving along x at `speed` cm/s each."""
    x = np.concatenate([[0.0], np.cumsum(speed[1:] / FPS)])
    positions = np.zeros((len(speed), 2, 3))
    positions[:, :, 0] = x[:, None]
    return positions


def speech_like_envelope(rng: np.random.Generator, frames: int) -> np.ndarray:
    """Loudness in dB: bursts of speech (-20 dB) between silences (-60 dB) of random length."""
    level = np.full(frames, -60.0)
    t = 0
    while t < frames:
        talk = int(rng.uniform(1.0, 4.0) * FPS)
        level[t : t + talk] = -20.0 + 3.0 * rng.standard_normal(min(talk, frames - t))
        t += talk + int(rng.uniform(0.5, 3.0) * FPS)
    return level


def test_motion_that_follows_the_loudness_has_a_high_gain_at_its_lag():
    rng = np.random.default_rng(3)
    level = speech_like_envelope(rng, 60 * FPS)
    lag = 6  # the hands follow the voice by 0.2 s
    speed = np.roll(np.clip(level + 60.0, 0.0, None), lag)
    result = coupling(level, wrists_moving_with(speed), WRISTS)
    assert result["matched"] > 0.95
    assert abs(result["mismatched"]) < 0.3
    assert result["gain"] > 0.65


def test_motion_unrelated_to_the_speech_has_no_gain():
    rng = np.random.default_rng(4)
    level = speech_like_envelope(rng, 60 * FPS)
    other = speech_like_envelope(np.random.default_rng(5), 60 * FPS)
    result = coupling(level, wrists_moving_with(np.clip(other + 60.0, 0.0, None)), WRISTS)
    assert abs(result["gain"]) < 0.15


def test_a_clip_too_short_for_shifted_audio_has_no_coupling():
    level = speech_like_envelope(np.random.default_rng(6), 10 * FPS)
    assert coupling(level, wrists_moving_with(np.ones(10 * FPS)), WRISTS) is None


def test_a_still_figure_while_talking_is_frozen_for_exactly_that_long():
    frames = 20 * FPS
    speed = np.full(frames, 30.0)
    speed[5 * FPS : 9 * FPS] = 0.5  # 4 s of stillness
    speaking = np.ones(frames, bool)
    frozen = frozen_seconds(wrists_moving_with(speed), WRISTS, speaking)
    assert abs(frozen - 4.0) < 0.5  # the moving average blurs the edges by a few frames
    assert frozen_seconds(wrists_moving_with(speed), WRISTS, np.zeros(frames, bool)) == 0.0


def assert_talking_found_in_words(wav, transcript, scratch, least_found: float, least_near: float) -> None:
    samples, rate = soundfile.read(wav, always_2d=True)
    in_words = frames_in_words(wav, transcript, scratch)
    detected = talking(level_db(samples.mean(axis=1), rate, len(in_words)))
    assert detected[in_words].mean() > least_found, f"{wav.name}: words are found as talking"
    near_words = np.convolve(in_words, np.ones(FPS), mode="same") > 0  # within half a second of a word
    assert near_words[detected].mean() > least_near, f"{wav.name}: talking is found near words only"


def test_talking_is_found_where_the_transcript_has_words(tmp_path):
    assert_talking_found_in_words(SPEECH / "mary.wav", SPEECH / "mary.TextGrid", tmp_path, 0.9, 0.9)


@pytest.mark.parametrize("name", MONOLOGUES)
def test_talking_is_found_in_a_room_recording_whose_speech_is_near_its_noise_floor(name, tmp_path):
    """speech-real's monologues: speech 13-19 dB above the room's floor, pauses of a few tenths of a second."""
    wav = DEFAULT_REAL_SPEECH / f"{name}.wav"
    assert_talking_found_in_words(wav, wav.with_suffix(".TextGrid"), tmp_path, 0.85, 0.85)
