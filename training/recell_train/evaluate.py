"""python -m recell_train.evaluate --bundle DIR (--data GENEA_DIR | --speech DIR):
objective metrics of a bundle.

With --data: on the held-out clips (GENEA_DIR/val) against their ground
truth, in both modes (with the transcript, and audio only), written to
DIR/metrics.json. With --speech: on a folder of speech recordings without
motion (every *.wav in it; a .TextGrid or .tsv of the same name adds the
transcript mode), per recording and over all, written to --out or printed.
The figures over all clips also go into the "metrics" of DIR/bundle.json
("validation" and "real_speech", or the key of --record-as), which `GET /v1/model`
reports.

All metrics work on 3-D joint positions (from `recell positions`):
- average acceleration and jerk (second and third finite differences, norm
  per joint, times fps^2 and fps^3) of the upper body, and the jerk of the
  wrists alone, cm/s^2 and cm/s^3;
- mean wrist speed (both wrists, cm/s), over all frames and over the frames
  where the speaker talks;
- Hellinger distance between the histograms of wrist speeds of generated and
  natural motion, sqrt(1 - sum sqrt(p q)), 0 = identical;
- beat consistency: motion beats (local minima of upper-body speed) scored by
  exp(-d^2 / (2 sigma^2)) with d the distance to the nearest audio onset
  (librosa), sigma 0.1 s, averaged over beats;
- speech-motion coupling: loudness envelope = 20 log10 of the RMS of each
  1/30 s of the audio; hand speed = the summed speed of both wrists; both
  smoothed by a 15-frame moving average; matched r = the largest Pearson r
  over lags of -15..15 frames; mismatched r = the mean of the same with the
  envelope circularly shifted by 12 evenly spaced offsets at least 5 s from
  zero; gain = matched - mismatched (clips under 10.5 s have none); over
  several clips the mean gain, with its standard error across clips;
- the longest frozen stretch: the longest run of frames, while the speaker
  talks, in which both wrists move slower than 2 cm/s (each wrist's speed
  smoothed by the same 15-frame moving average, so that jitter of a few
  millimetres does not count as a gesture; seconds, over 3 s counts as
  frozen). On held-out clips the speaker talks inside the words of their
  transcript; on recordings without motion, talking is found from the audio
  alone (`talking`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import librosa
import numpy as np
import soundfile
from scipy.ndimage import binary_closing, binary_opening
from scipy.signal import argrelextrema
from tqdm import tqdm

from recell_train import recell
from recell_train.data import DataError
from recell_train.infer import speech_features, write_bvh
from recell_train.reference import Trained, generate
from recell_train.synth.corpus import level_db
from recell_train.synth.motion import FPS
from recell_train.synth.prosody import speech_threshold

UPPER_BODY = [
    "b_spine0",
    "b_spine1",
    "b_spine2",
    "b_spine3",
    "b_neck0",
    "b_head",
    "b_l_shoulder",
    "b_r_shoulder",
    "b_l_arm",
    "b_r_arm",
    "b_l_forearm",
    "b_r_forearm",
    "b_l_wrist",
    "b_r_wrist",
]
WRISTS = ["b_l_wrist", "b_r_wrist"]
SPEED_BINS = np.arange(0.0, 305.0, 5.0)  # cm/s
BEAT_SIGMA = 0.1  # seconds
COUPLING_SMOOTHING = 15  # frames of the moving average on envelope and hand speed
COUPLING_LAGS = 15  # frames either way
MISMATCH_OFFSETS, MISMATCH_MIN_SECONDS = 12, 5.0
FROZEN_SPEED, FROZEN_SECONDS = 2.0, 3.0  # cm/s, s


def joint_indices(skeleton: dict, names: list[str]) -> list[int]:
    listed = [j["name"] for j in skeleton["joints"]]
    return [listed.index(n) for n in names]


def speeds(positions: np.ndarray, joints: list[int]) -> np.ndarray:
    """(frames - 1, joints) speed in cm/s."""
    return np.linalg.norm(np.diff(positions[:, joints], axis=0), axis=2) * FPS


def acceleration_and_jerk(positions: np.ndarray, joints: list[int]) -> tuple[float, float]:
    p = positions[:, joints]
    acceleration = np.linalg.norm(np.diff(p, 2, axis=0), axis=2).mean() * FPS**2
    jerk = np.linalg.norm(np.diff(p, 3, axis=0), axis=2).mean() * FPS**3
    return float(acceleration), float(jerk)


def histogram(values: np.ndarray) -> np.ndarray:
    counts, _ = np.histogram(np.clip(values, 0, SPEED_BINS[-1] - 1e-6), bins=SPEED_BINS)
    return counts / max(counts.sum(), 1)


def hellinger(p: np.ndarray, q: np.ndarray) -> float:
    return float(np.sqrt(max(0.0, 1.0 - np.sum(np.sqrt(p * q)))))


def motion_beats(positions: np.ndarray, joints: list[int]) -> np.ndarray:
    """Times (s) of local minima of the mean upper-body speed."""
    speed = np.convolve(speeds(positions, joints).mean(axis=1), np.ones(3) / 3, mode="same")
    minima = argrelextrema(speed, np.less, order=5)[0]
    return (minima + 1) / FPS


def beat_consistency(beats: np.ndarray, onsets: np.ndarray) -> float:
    if len(beats) == 0 or len(onsets) == 0:
        return 0.0
    distance = np.abs(beats[:, None] - onsets[None, :]).min(axis=1)
    return float(np.exp(-(distance**2) / (2 * BEAT_SIGMA**2)).mean())


def moving_average(values: np.ndarray, frames: int = COUPLING_SMOOTHING) -> np.ndarray:
    return np.convolve(values, np.ones(frames) / frames, mode="same")


def hand_speed(positions: np.ndarray, wrists: list[int]) -> np.ndarray:
    """(frames,) summed speed of both wrists, cm/s; frame t holds the step from t - 1 to t."""
    speed = speeds(positions, wrists).sum(axis=1)
    return np.concatenate([speed[:1], speed])


def best_lagged_r(envelope: np.ndarray, speed: np.ndarray) -> float:
    """The largest Pearson r of envelope[t] with speed[t + lag] over the lags."""
    best = -1.0
    for lag in range(-COUPLING_LAGS, COUPLING_LAGS + 1):
        a = envelope[max(0, -lag) : len(envelope) - max(0, lag)]
        b = speed[max(0, lag) : len(speed) - max(0, -lag)]
        if a.std() > 0 and b.std() > 0:
            best = max(best, float(np.corrcoef(a, b)[0, 1]))
    return best


def coupling(level: np.ndarray, positions: np.ndarray, wrists: list[int]) -> dict | None:
    """Matched r, mismatched r and their gap (module documentation); None for a short clip."""
    n = min(len(level), len(positions))
    margin = int(MISMATCH_MIN_SECONDS * FPS)
    if n <= 2 * margin + COUPLING_SMOOTHING:
        return None
    envelope = moving_average(level[:n])
    speed = moving_average(hand_speed(positions[:n], wrists))
    matched = best_lagged_r(envelope, speed)
    offsets = np.linspace(margin, n - margin, MISMATCH_OFFSETS).round().astype(int)
    mismatched = float(np.mean([best_lagged_r(np.roll(envelope, k), speed) for k in offsets]))
    return {"matched": matched, "mismatched": mismatched, "gain": matched - mismatched}


def bridged(voiced: np.ndarray) -> np.ndarray:
    """Pauses under 0.5 s bridged, blips under 0.2 s dropped."""
    return binary_opening(binary_closing(voiced, np.ones(int(0.5 * FPS))), np.ones(int(0.2 * FPS)))


# How far above its noise floor (10th-percentile level) a recording counts as talking. A room
# recording's speech sits only 13-19 dB above its floor (speech-real's monologues), so soft syllables
# lie within 10 dB of it: at 10 dB the detector found 18-47 % of the frames of their MFA words, at
# 3 dB 91-99 % (tests/test_evaluate.py; training/README.md, "Where a recording talks").
TALKING_ABOVE_FLOOR_DB = 3.0


def talking(level: np.ndarray) -> np.ndarray:
    """(frames,) True where someone speaks, from the loudness envelope alone: within 30 dB of the
    recording's loud level and TALKING_ABOVE_FLOOR_DB above its noise floor."""
    envelope = np.convolve(level, np.ones(5) / 5, mode="same")
    return bridged(envelope > speech_threshold(envelope, TALKING_ABOVE_FLOOR_DB, 30.0))


def in_words(features: np.ndarray, text_columns: list[int]) -> np.ndarray:
    """(frames,) True inside the transcript's words: `recell features` spreads them over the text columns."""
    return bridged(features[:, text_columns[0] : text_columns[1]].any(axis=1))


def longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for value in mask:
        run = run + 1 if value else 0
        best = max(best, run)
    return best


def frozen_seconds(positions: np.ndarray, wrists: list[int], speaking: np.ndarray) -> float:
    """The longest stretch of talking frames in which both wrists are slower than FROZEN_SPEED."""
    smoothed = np.stack([moving_average(wrist) for wrist in speeds(positions, wrists).T], axis=1)
    still = (smoothed < FROZEN_SPEED).all(axis=1)
    n = min(len(still), len(speaking) - 1)
    return longest_run(still[:n] & speaking[1 : n + 1]) / FPS


def wrist_jerk(positions: np.ndarray, wrists: list[int]) -> float:
    return acceleration_and_jerk(positions, wrists)[1]


def rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(float(value), digits)


def standard_error(values: list[float]) -> float | None:
    """Of the mean of `values`: how far a mean gain over these clips may be from the mean over many more."""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else None


def summary(items: list[dict], natural_hist: np.ndarray | None, wrists: list[int], upper: list[int]) -> dict:
    """Metrics over clips; each item holds positions, level (dB per frame), onsets and where the
    speaker talks (speaking, per frame)."""
    acc_jerk = np.array([acceleration_and_jerk(i["positions"], upper) for i in items])
    wrist_speeds = np.concatenate([speeds(i["positions"], wrists).ravel() for i in items])
    speaking_speeds = np.concatenate(
        [speeds(i["positions"], wrists)[i["speaking"][1 : len(i["positions"])]].ravel() for i in items]
    )
    couplings = [c for c in (coupling(i["level"], i["positions"], wrists) for i in items) if c is not None]
    result = {
        "acceleration_cm_s2": round(float(acc_jerk[:, 0].mean()), 2),
        "jerk_cm_s3": round(float(acc_jerk[:, 1].mean()), 1),
        "wrist_jerk_cm_s3": round(float(np.mean([wrist_jerk(i["positions"], wrists) for i in items])), 1),
        "wrist_speed_mean_cm_s": round(float(wrist_speeds.mean()), 2),
        "wrist_speed_speaking_cm_s": round(float(speaking_speeds.mean()), 2) if len(speaking_speeds) else None,
        "frozen_longest_s": round(max(frozen_seconds(i["positions"], wrists, i["speaking"]) for i in items), 2),
        "beat_consistency": round(
            float(np.mean([beat_consistency(motion_beats(i["positions"], upper), i["onsets"]) for i in items])), 4
        ),
        "coupling_matched": rounded(np.mean([c["matched"] for c in couplings]) if couplings else None, 4),
        "coupling_mismatched": rounded(np.mean([c["mismatched"] for c in couplings]) if couplings else None, 4),
        "coupling_gain": rounded(np.mean([c["gain"] for c in couplings]) if couplings else None, 4),
        "coupling_clips": len(couplings),
        "coupling_gain_standard_error": rounded(standard_error([c["gain"] for c in couplings]), 4),
    }
    if natural_hist is not None:
        result["hellinger_wrist_speed_vs_natural"] = round(hellinger(histogram(wrist_speeds), natural_hist), 4)
    return result


class Generator:
    """A bundle's reference model turning recordings into joint positions."""

    def __init__(self, bundle: Path, scratch: Path, trained: Trained | None = None) -> None:
        """`trained` in place of the bundle's own weights (a model of the same features and skeleton)."""
        self.bundle, self.scratch = bundle, scratch
        self.trained = trained or Trained.load(bundle / "weights.pt")
        description = json.loads((bundle / "bundle.json").read_text())
        skeleton = description["skeleton"]
        self.text_columns = description["input"]["text_columns"]
        self.upper, self.wrists = joint_indices(skeleton, UPPER_BODY), joint_indices(skeleton, WRISTS)

    def features(self, wav: Path, words: Path | None) -> np.ndarray:
        return speech_features(self.bundle, wav, words)

    def positions(self, features: np.ndarray) -> np.ndarray:
        generation = generate(self.trained, features)
        out = self.scratch / "generated.bvh"
        write_bvh(self.bundle, generation.poses, out)
        return recell.joint_positions(out)


def recording(wav: Path, frames: int | None = None) -> dict:
    samples, rate = soundfile.read(wav, dtype="float32", always_2d=True)
    samples = samples.mean(axis=1)  # channels mixed as `recell` reads them
    frames = frames or int(len(samples) * FPS / rate)
    onsets = librosa.onset.onset_detect(y=samples, sr=rate, units="time")
    return {"level": level_db(samples, rate, frames), "onsets": onsets}


def unscripted_recording(wav: Path) -> dict:
    """A recording without motion or transcript: where the speaker talks is found from the audio alone."""
    audio = recording(wav)
    audio["speaking"] = talking(audio["level"])
    return audio


def evaluate(bundle: Path, genea: Path, limit: int | None = None) -> dict:
    """On held-out clips, where the speaker talks is read from their transcript (the partner's
    speech is not theirs)."""
    clips = sorted((genea / "val" / "wav").glob("*.wav"))[:limit]
    if not clips:
        raise DataError(f"{genea / 'val' / 'wav'}: no held-out clips to evaluate on")
    collected: dict[str, list[dict]] = {"natural": [], "with_transcript": [], "audio_only": []}
    with tempfile.TemporaryDirectory() as scratch:
        generator = Generator(bundle, Path(scratch))
        for wav in tqdm(clips, desc="evaluate", unit="clip"):
            natural = recell.joint_positions(genea / "val" / "bvh" / f"{wav.stem}.bvh")
            with_words = generator.features(wav, genea / "val" / "tsv" / f"{wav.stem}.tsv")
            audio = {**recording(wav, len(natural)), "speaking": in_words(with_words, generator.text_columns)}
            collected["natural"].append({"positions": natural, **audio})
            collected["with_transcript"].append({"positions": generator.positions(with_words), **audio})
            audio_only = generator.features(wav, None)
            collected["audio_only"].append({"positions": generator.positions(audio_only), **audio})
    natural_hist = histogram(
        np.concatenate([speeds(i["positions"], generator.wrists).ravel() for i in collected["natural"]])
    )
    results: dict = {"clips": len(clips), "data": str(genea)}
    for mode, items in collected.items():
        results[mode] = summary(items, natural_hist, generator.wrists, generator.upper)
    return results


def transcript_of(wav: Path) -> Path | None:
    for suffix in (".TextGrid", ".tsv"):
        if wav.with_suffix(suffix).is_file():
            return wav.with_suffix(suffix)
    return None


def speech_recordings(folder: Path) -> list[Path]:
    """The .wav recordings of a folder of speech, in name order; a folder without any is an error."""
    wavs = sorted(folder.glob("*.wav"))
    if not wavs:
        raise DataError(f"{folder}: no .wav recordings")
    return wavs


def evaluate_speech(bundle: Path, folder: Path) -> dict:
    """Motion statistics of a bundle on recordings without motion, per file and over all: audio
    only over every recording, and both modes over the recordings that have a transcript."""
    wavs = speech_recordings(folder)
    modes: dict[str, list[dict]] = {"audio_only": [], "transcribed_audio_only": [], "with_transcript": []}
    results: dict = {"data": str(folder), "recordings": {}}
    with tempfile.TemporaryDirectory() as scratch:
        generator = Generator(bundle, Path(scratch))
        for wav in tqdm(wavs, desc="evaluate", unit="recording"):
            audio = unscripted_recording(wav)
            words = transcript_of(wav)
            per_file = {"seconds": round(len(audio["level"]) / FPS, 2), "transcript": words.name if words else None}
            for mode, transcript in (("audio_only", None), ("with_transcript", words)):
                if mode == "with_transcript" and transcript is None:
                    continue
                item = {"positions": generator.positions(generator.features(wav, transcript)), **audio}
                modes[mode].append(item)
                if mode == "audio_only" and words is not None:
                    modes["transcribed_audio_only"].append(item)
                per_file[mode] = summary([item], None, generator.wrists, generator.upper)
            results["recordings"][wav.name] = per_file
    for mode, items in modes.items():
        results[mode] = summary(items, None, generator.wrists, generator.upper) if items else None
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--bundle", type=Path, required=True)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", type=Path, help="GENEA-layout folder whose val/ clips to use")
    source.add_argument("--speech", type=Path, help="folder of speech recordings without motion")
    parser.add_argument("--limit", type=int, help="with --data: evaluate on the first N held-out clips only")
    parser.add_argument("--out", type=Path, help="JSON file to write (--data: default DIR/metrics.json)")
    parser.add_argument(
        "--record-as",
        metavar="KEY",
        help='the key of bundle.json\'s "metrics" that keeps the figures (default: "validation" with --data, '
        '"real_speech" with --speech), so that a second set of recordings does not replace the first',
    )
    args = parser.parse_args(argv)
    try:
        metrics = (
            evaluate(args.bundle, args.data, args.limit) if args.data else evaluate_speech(args.bundle, args.speech)
        )
    except (DataError, recell.RecellError) as error:
        sys.exit(f"error: {error}")
    out = args.out or (args.bundle / "metrics.json" if args.data else None)
    if out:
        out.write_text(json.dumps(metrics, indent=2) + "\n")
    overall = {k: v for k, v in metrics.items() if k != "recordings"}
    record_in_bundle(args.bundle, args.record_as or ("validation" if args.data else "real_speech"), overall)
    print(json.dumps(overall, indent=2))


def record_in_bundle(bundle: Path, key: str, metrics: dict) -> None:
    """Keeps the figures in bundle.json too, where the server reports them (`GET /v1/model`)."""
    path = bundle / "bundle.json"
    description = json.loads(path.read_text())
    description["metrics"][key] = metrics
    path.write_text(json.dumps(description, indent=1) + "\n")


if __name__ == "__main__":
    main()
