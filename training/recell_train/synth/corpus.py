"""One synthetic clip: a conversation timeline, its mixed audio, the target
speaker's transcript and the motion that goes with it.

A clip is the target speaker talking in turns of one to three sentences,
with pauses and silences of varied length; in some clips a partner (another
voice, quieter, never in the transcript) takes turns too, and the target
speaker listens. Augmentation: level changes per sentence, the clip's overall
level, background noise, a room's reverberation, band-limiting to 8 kHz. In a
share of the training clips the speaker is a real recording instead of a TTS
voice (`real`); those clips have no transcript.

The motion generator hears the speaker's own dry track. With
`relative_level` it hears it referenced to the speaker's median voiced level,
so that a gesture follows how loud a phrase is for this speaker, not how near
the microphone was; a model that hears the input through a level normaliser
can learn that, and nothing else of the clip's level. With
`loudness_contour_db` the speaker's track first gets a slow random gain (about
half a second between rises and falls), which the motion follows like any
other loudness: the TTS voices' stress and phrasing follow rules, and a
contour makes loudness a cue of its own, apart from what is said.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from math import gcd
from pathlib import Path

import numpy as np
from scipy.signal import butter, fftconvolve, resample_poly, sosfiltfilt

from .motion import FPS, Skeleton, animate, smooth_noise
from .prosody import SpokenWord, relative_to_speaker
from .real import RealSpeech
from .sentences import SentenceMaker
from .tts import ESPEAK_VOICES, FESTIVAL_VOICES, FLITE_VOICES, Synthesizer, Utterance, Voice

SAMPLE_RATE = 44100  # as the GENEA 2022 recordings
LOUDNESS_CONTOUR_SECONDS = 0.3  # the contour's smoothing, Gaussian sigma


@dataclass
class ClipPlan:
    """Settings of the corpus that every clip follows."""

    clip_seconds: tuple[float, float] = (40.0, 80.0)
    partner_share: float = 0.5  # share of clips with a conversation partner
    speaker_dbfs: tuple[float, float] = (-22.0, -16.0)  # range of the speaker's RMS level over their speech
    relative_level: bool = False  # the motion follows the level relative to the speaker's own (see above)
    noise_share: float = 0.6
    noise_snr_db: tuple[float, float] = (15.0, 40.0)
    reverb_share: float = 0.0  # share of clips heard in a reverberant room
    band_limit_share: float = 0.3
    real_share: float = 0.0  # share of training clips whose speaker is a real recording from real_speech
    real_speech: Path | None = None  # a folder of WAV files (those with a TextGrid beside them are left out)
    loudness_contour_db: float = 0.0  # std of a slow random gain on the speaker's track, which the motion follows
    beat_scale: float = 1.0  # the size of the beat strokes, relative to the generator's own


@dataclass
class Clip:
    audio: np.ndarray  # float32 at SAMPLE_RATE
    words: list[SpokenWord]  # the target speaker's, as the motion generator heard them
    channels: np.ndarray  # BVH channel values, (frames, 498)
    info: dict = field(default_factory=dict)
    transcribed: bool = True  # the words are the transcript (a real recording's are voiced stretches, unnamed)

    @property
    def seconds(self) -> float:
        return len(self.audio) / SAMPLE_RATE


def draw_voice(rng: np.random.Generator, unlike: Voice | None = None) -> Voice:
    while True:
        engine = rng.choice(["espeak", "flite", "festival"], p=[0.4, 0.3, 0.3])
        names = {"espeak": ESPEAK_VOICES, "flite": FLITE_VOICES, "festival": FESTIVAL_VOICES}[engine]
        voice = Voice(
            str(engine), str(rng.choice(names)), float(rng.uniform(0.8, 1.25)), float(rng.uniform(0.75, 1.35))
        )
        if unlike is None or voice.name != unlike.name:
            return voice


def to_rate(samples: np.ndarray, rate: int) -> np.ndarray:
    if rate == SAMPLE_RATE:
        return samples.astype(np.float64)
    common = gcd(rate, SAMPLE_RATE)
    return resample_poly(samples.astype(np.float64), SAMPLE_RATE // common, rate // common)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x) + 1e-12))


def noise(rng: np.random.Generator, length: int) -> np.ndarray:
    """White, pink or brown noise of unit RMS."""
    colour = rng.choice(["white", "pink", "brown"])
    white = rng.standard_normal(length)
    if colour == "white":
        shaped = white
    else:
        spectrum = np.fft.rfft(white)
        freqs = np.fft.rfftfreq(length, 1.0 / SAMPLE_RATE)
        exponent = 0.5 if colour == "pink" else 1.0
        spectrum[1:] /= freqs[1:] ** exponent
        spectrum[0] = 0.0
        shaped = np.fft.irfft(spectrum, length)
    return shaped / rms(shaped)


def room_response(rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """A room's impulse response: the direct sound, then a diffuse tail of exponentially decaying
    noise (reverberation time 0.2-0.8 s) whose energy is 6 dB under to 6 dB over the direct
    sound's, as from a near talker to one across a meeting room."""
    rt60 = rng.uniform(0.2, 0.8)
    direct_to_reverberant_db = rng.uniform(-6.0, 6.0)
    times = np.arange(int(rt60 * SAMPLE_RATE)) / SAMPLE_RATE
    tail = rng.standard_normal(len(times)) * 10 ** (-3.0 * times / rt60)
    tail[: int(0.003 * SAMPLE_RATE)] = 0.0  # the first reflections arrive a few milliseconds late
    tail *= 10 ** (-direct_to_reverberant_db / 20) / np.sqrt(np.sum(tail**2))
    tail[0] = 1.0
    return tail, {"reverb_rt60_s": round(rt60, 2), "direct_to_reverberant_db": round(direct_to_reverberant_db, 1)}


def loudness_contour(rng: np.random.Generator, length: int, std_db: float) -> np.ndarray:
    """(length,) gains at SAMPLE_RATE: a random level in dB, smooth over LOUDNESS_CONTOUR_SECONDS and of
    standard deviation `std_db`, so that a clip's loudness rises and falls in ways no TTS voice's rules make."""
    frames = length * FPS // SAMPLE_RATE + 2  # the last sample lies within the frames
    db = std_db * smooth_noise(rng, frames, LOUDNESS_CONTOUR_SECONDS)[:, 0]
    at = np.arange(length) * FPS / SAMPLE_RATE
    return 10 ** (np.interp(at, np.arange(frames), db) / 20)


def frame_rms(samples: np.ndarray, rate: int, frames: int) -> np.ndarray:
    """RMS of each motion frame's share of the samples (zeros past the end)."""
    hop = rate // FPS
    padded = np.pad(samples, (0, max(0, frames * hop - len(samples))))[: frames * hop]
    return np.sqrt(np.mean(padded.reshape(frames, hop) ** 2, axis=1) + 1e-12)


def level_db(samples: np.ndarray, rate: int, frames: int) -> np.ndarray:
    """Loudness per motion frame in dB (RMS of the frame's samples)."""
    return 20 * np.log10(frame_rms(samples, rate, frames))


@dataclass
class Conversation:
    """A clip's speech: the mixed audio, the loudness of the speaker's own track and who said what."""

    audio: np.ndarray  # float32 at SAMPLE_RATE
    speaker_level_db: np.ndarray  # per motion frame
    speaker_words: list[SpokenWord]
    partner_words: list[SpokenWord]
    info: dict

    @property
    def frames(self) -> int:
        return len(self.speaker_level_db)


def make_clip(
    rng: np.random.Generator, synth: Synthesizer, skeleton: Skeleton, plan: ClipPlan, real: RealSpeech | None = None
) -> Clip:
    """A clip whose speaker is a TTS voice, or with `real`, real recordings (and then no transcript)."""
    talk = converse(rng, synth, plan, real)
    channels = animate(
        skeleton, talk.frames, talk.speaker_words, talk.speaker_level_db, talk.partner_words, rng, plan.beat_scale
    )
    return Clip(talk.audio, talk.speaker_words, channels, talk.info, transcribed=real is None)


def converse(
    rng: np.random.Generator, synth: Synthesizer, plan: ClipPlan, real: RealSpeech | None = None
) -> Conversation:
    sentences = SentenceMaker(rng)
    speaker = None if real else draw_voice(rng)
    speaker_line: Callable[[], Utterance] = (
        (lambda: real.draw(rng)) if real else (lambda: synth.speak(sentences.sentence(), speaker))
    )
    partner = draw_voice(rng, unlike=speaker) if rng.random() < plan.partner_share else None
    target = rng.uniform(*plan.clip_seconds)
    placed: list[tuple[float, np.ndarray, bool]] = []  # (start, samples at SAMPLE_RATE, is speaker)
    speaker_words: list[SpokenWord] = []
    partner_words: list[SpokenWord] = []
    t = rng.uniform(0.3, 2.0)
    while t < target:
        speaker_turn = partner is None or rng.random() < 0.65
        for _ in range(rng.integers(1, 4 if speaker_turn else 3)):
            utterance = speaker_line() if speaker_turn else synth.speak(sentences.sentence(), partner)
            gain = 10 ** (rng.uniform(-6.0, 3.0) / 20) if speaker_turn else 10 ** (rng.uniform(-24.0, -14.0) / 20)
            placed.append((t, gain * to_rate(utterance.samples, utterance.sample_rate), speaker_turn))
            spoken = [SpokenWord(w.text, t + w.start, t + w.end) for w in utterance.words]
            (speaker_words if speaker_turn else partner_words).extend(spoken)
            t += utterance.duration + rng.uniform(0.1, 0.7)
        t += rng.uniform(0.3, 1.5) if rng.random() < 0.7 else rng.uniform(2.0, 5.0)
    seconds = t + rng.uniform(0.5, 1.5)
    length = int(seconds * SAMPLE_RATE)
    own, other = np.zeros(length), np.zeros(length)
    for start, samples, is_speaker in placed:
        at = int(start * SAMPLE_RATE)
        track = own if is_speaker else other
        end = min(length, at + len(samples))
        track[at:end] += samples[: end - at]

    # Drawn only when asked for, so that a corpus without it is the one made before.
    if plan.loudness_contour_db > 0:
        own *= loudness_contour(rng, length, plan.loudness_contour_db)
    speaker_dbfs = rng.uniform(*plan.speaker_dbfs)
    level = 10 ** (speaker_dbfs / 20) / rms(own[own != 0] if np.any(own) else own)
    own, other = own * level, other * level
    mix = own + other
    info = {
        "speaker": speaker.label() if speaker else "real recordings",
        "partner": partner.label() if partner else None,
        "speaker_dbfs": round(speaker_dbfs, 1),
    }
    # Drawn only when rooms are asked for, so that a corpus without them is the one made before.
    if plan.reverb_share > 0 and rng.random() < plan.reverb_share:
        response, room = room_response(rng)
        mix = fftconvolve(mix, response)[:length]
        info.update(room)
    if rng.random() < plan.noise_share:
        snr = rng.uniform(*plan.noise_snr_db)
        mix += noise(rng, length) * rms(own[own != 0]) * 10 ** (-snr / 20)
        info["noise_snr_db"] = round(snr, 1)
    if rng.random() < plan.band_limit_share:
        mix = sosfiltfilt(butter(8, 8000, fs=SAMPLE_RATE, output="sos"), mix)
        info["band_limited_hz"] = 8000
    peak = np.max(np.abs(mix))
    if peak > 0.99:
        mix *= 0.99 / peak
        own *= 0.99 / peak

    frames = int(seconds * FPS)
    info["speaker_speech_seconds"] = round(sum(w.end - w.start for w in speaker_words), 2)
    info["partner_speech_seconds"] = round(sum(w.end - w.start for w in partner_words), 2)
    own_level = level_db(own, SAMPLE_RATE, frames)
    if plan.relative_level:
        own_level = relative_to_speaker(own_level, speaker_words)
    return Conversation(mix.astype(np.float32), own_level, speaker_words, partner_words, info)
