"""What the motion generator hears of the speaker, and nothing it could not.

Per motion frame: the loudness of the speaker's own track in dB. From it and
the word timings: phrases (words grouped where the speaker pauses), each
phrase's emphasis (how loud it is spoken) and its prominent syllables (the
peaks of the loudness envelope, where beat strokes land). Every choice the
generator makes per phrase is a function of these, and each can be heard in
the mix the model gets (the first MFCC coefficient follows the loudness), so
a model can learn the choices instead of averaging over coin flips.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks

FPS = 30
QUIET_DB, LOUD_DB = -34.0, -20.0  # a phrase's mean voiced level mapped to emphasis 0 and 1
VOICED_DB = -45.0  # frames above this level count as voiced
PEAK_PROMINENCE_DB = 3.0  # a syllable nucleus stands this far above the dips beside it
PEAK_SPACING = 0.28  # seconds: no two strokes closer than this
# Where a speaker's median voiced level is put when the generator hears levels relative to the
# speaker's own: the median of clips spoken at the default -22 to -16 dBFS, so that the thresholds
# above keep their meaning.
SPEAKER_MEDIAN_DB = -23.0
VOICED_SPAN_DB = 25.0  # frames of the words within this of their loud frames (95th percentile) are voiced


@dataclass(frozen=True)
class SpokenWord:
    text: str
    start: float
    end: float


@dataclass
class Peak:
    frame: int
    strength: float  # 0 .. 1: how loud the syllable is


@dataclass
class Phrase:
    words: list[SpokenWord]
    start: float = field(init=False)
    end: float = field(init=False)
    emphasis: float = 0.0  # 0 (quiet) .. 1 (loud), from the phrase's mean voiced level
    peaks: list[Peak] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.start, self.end = self.words[0].start, self.words[-1].end

    @property
    def seconds(self) -> float:
        return self.end - self.start


def phrases_of(words: list[SpokenWord], gap: float = 0.22, longest: float = 3.0) -> list[Phrase]:
    """Words grouped where the speaker pauses, and long runs cut into pieces."""
    groups: list[list[SpokenWord]] = []
    for word in sorted(words, key=lambda w: w.start):
        if groups and word.start - groups[-1][-1].end < gap and word.end - groups[-1][0].start < longest:
            groups[-1].append(word)
        else:
            groups.append([word])
    return [Phrase(g) for g in groups]


def speech_threshold(level_db: np.ndarray, above_floor_db: float, below_peak_db: float) -> float:
    """The level above which a recording counts as speech: `above_floor_db` over its noise floor (its
    10th percentile level) and no further than `below_peak_db` under its loud frames (95th percentile)."""
    return float(max(np.percentile(level_db, 10) + above_floor_db, np.percentile(level_db, 95) - below_peak_db))


def relative_to_speaker(level_db: np.ndarray, words: list[SpokenWord]) -> np.ndarray:
    """`level_db` shifted so that the median level of the speaker's voiced frames is SPEAKER_MEDIAN_DB:
    what is loud or quiet for this speaker, wherever the microphone was."""
    spoken = level_db[speaking_mask(words, len(level_db)) > 0]
    if not len(spoken):
        return level_db
    voiced = spoken[spoken > np.percentile(spoken, 95) - VOICED_SPAN_DB]
    return level_db - np.median(voiced) + SPEAKER_MEDIAN_DB


def level_to_unit(db: np.ndarray | float) -> np.ndarray | float:
    return np.clip((np.asarray(db) - QUIET_DB) / (LOUD_DB - QUIET_DB), 0.0, 1.0)


def syllable_peaks(level_db: np.ndarray) -> np.ndarray:
    """Frames of the prominent loudness peaks of a (frames,) dB envelope."""
    envelope = gaussian_filter1d(level_db, 1.0)
    frames, _ = find_peaks(
        envelope, height=VOICED_DB + 10.0, prominence=PEAK_PROMINENCE_DB, distance=int(PEAK_SPACING * FPS)
    )
    return frames


def analyse(words: list[SpokenWord], level_db: np.ndarray) -> list[Phrase]:
    """The speaker's phrases with their emphasis and syllable peaks."""
    phrases = phrases_of(words)
    peaks = syllable_peaks(level_db)
    for phrase in phrases:
        first, last = int(phrase.start * FPS), int(phrase.end * FPS) + 1
        voiced = level_db[first:last][level_db[first:last] > VOICED_DB]
        phrase.emphasis = float(level_to_unit(voiced.mean())) if len(voiced) else 0.0
        inside = peaks[(peaks >= first) & (peaks < last)]
        phrase.peaks = [Peak(int(f), float(level_to_unit(level_db[f] - 4.0))) for f in inside]
    return phrases


def speaking_mask(spans: Sequence[Phrase | SpokenWord], frames: int) -> np.ndarray:
    """1.0 in the frames of the phrases (or words), else 0.0."""
    speaking = np.zeros(frames)
    for span in spans:
        speaking[int(span.start * FPS) : int(span.end * FPS) + 1] = 1.0
    return speaking
