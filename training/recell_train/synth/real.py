"""Real recorded voices as the speaker of some training clips.

TTS voices are not real ones: a model trained only on them followed real
recordings weakly (training/README.md). So a share of the training clips has a
real recording, not a TTS voice, as the target speaker: its utterances are
cut from a folder of WAV files at the speaker's pauses and laid out in turns
like TTS sentences, with the same partners, levels and noise. The recordings
come without word timings, so the motion generator hears their words as the
voiced stretches of the loudness envelope, and their clips get an empty
transcript: the model learns them as speech without a transcript.

Recordings with a TextGrid beside them are left out: in
../shared/data/speech-real those are the three monologues kept as the
real-voice validation set.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile

from recell_train import recell

from .prosody import speech_threshold
from .tts import Utterance, Word

DEFAULT_REAL_SPEECH = recell.PROJECT_ROOT.parent / "shared" / "data" / "speech-real"
HOP_SECONDS = 0.01  # voice activity is judged per 10 ms
ABOVE_FLOOR_DB, BELOW_PEAK_DB = 6.0, 35.0  # voiced: this far above the noise floor, this close to the loud frames
BRIDGE_SECONDS = 0.05  # dips shorter than this stay inside a voiced stretch
SHORTEST_SECONDS = 0.06  # voiced stretches shorter than this are clicks, not speech
PAUSE_SECONDS = 0.5  # utterances are cut where the speaker pauses this long
MARGIN_SECONDS = (0.1, 0.15)  # audio kept before the first and after the last voiced stretch


def training_recordings(folder: Path) -> list[Path]:
    """The WAV files of `folder` that may be trained on: those without a TextGrid beside them."""
    if not folder.is_dir():
        raise FileNotFoundError(f"no folder of real speech at {folder}")
    held_out = {p.stem.lower() for p in folder.iterdir() if p.suffix.lower() == ".textgrid"}
    return sorted(p for p in folder.iterdir() if p.suffix.lower() == ".wav" and p.stem.lower() not in held_out)


def voiced_stretches(samples: np.ndarray, rate: int) -> list[tuple[float, float]]:
    """(start, end) seconds of the stretches where someone speaks, from the level alone."""
    hop = max(1, int(rate * HOP_SECONDS))
    frames = len(samples) // hop
    if frames == 0:
        return []
    power = np.mean(samples[: frames * hop].astype(np.float64).reshape(frames, hop) ** 2, axis=1)
    level = 10 * np.log10(power + 1e-12)
    voiced = level > speech_threshold(level, ABOVE_FLOOR_DB, BELOW_PEAK_DB)
    stretches: list[list[int]] = []
    for frame in np.flatnonzero(voiced):
        if stretches and frame - stretches[-1][1] <= BRIDGE_SECONDS / HOP_SECONDS:
            stretches[-1][1] = frame + 1
        else:
            stretches.append([frame, frame + 1])
    shortest = SHORTEST_SECONDS / HOP_SECONDS
    return [(a * HOP_SECONDS, b * HOP_SECONDS) for a, b in stretches if b - a >= shortest]


def utterances_of(samples: np.ndarray, rate: int) -> list[Utterance]:
    """A recording cut at its pauses; each utterance's voiced stretches stand for its words."""
    stretches = voiced_stretches(samples, rate)
    groups: list[list[tuple[float, float]]] = []
    for stretch in stretches:
        if groups and stretch[0] - groups[-1][-1][1] < PAUSE_SECONDS:
            groups[-1].append(stretch)
        else:
            groups.append([stretch])
    duration = len(samples) / rate
    utterances = []
    for group in groups:
        start = max(0.0, group[0][0] - MARGIN_SECONDS[0])
        end = min(duration, group[-1][1] + MARGIN_SECONDS[1])
        words = [Word("", a - start, b - start) for a, b in group]
        utterances.append(Utterance(samples[int(start * rate) : int(end * rate)], rate, words))
    return utterances


class RealSpeech:
    """The utterances of a folder's training recordings, drawn one at a time."""

    def __init__(self, folder: Path) -> None:
        self.recordings = training_recordings(folder)
        self.utterances: list[Utterance] = []
        for path in self.recordings:
            samples, rate = soundfile.read(path, dtype="float32", always_2d=True)
            self.utterances += utterances_of(samples.mean(axis=1), rate)
        if not self.utterances:
            raise ValueError(f"{folder}: no speech found in its recordings without a TextGrid")

    def draw(self, rng: np.random.Generator) -> Utterance:
        return self.utterances[rng.integers(len(self.utterances))]
