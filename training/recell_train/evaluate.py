"""python -m recell_train.evaluate --bundle DIR --data GENEA_DIR: objective
metrics of a bundle on held-out clips (GENEA_DIR/val) against their ground
truth, in both modes (with the transcript, and audio only), written to
DIR/metrics.json.

All metrics work on 3-D joint positions (from `recell positions`):
- average acceleration and jerk (second and third finite differences, norm
  per joint, times fps^2 and fps^3) of the upper body, cm/s^2 and cm/s^3;
- Hellinger distance between the histograms of wrist speeds of generated and
  natural motion, sqrt(1 - sum sqrt(p q)), 0 = identical;
- beat consistency: motion beats (local minima of upper-body speed) scored by
  exp(-d^2 / (2 sigma^2)) with d the distance to the nearest audio onset
  (librosa), sigma 0.1 s, averaged over beats;
- speech-motion coupling: correlation of wrist speed with the loudness of the
  speech, for motion with its own audio (matched) and with another clip's
  audio (mismatched), the GENEA 2022 appropriateness idea in objective form.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import librosa
import numpy as np
from scipy.signal import argrelextrema
from tqdm import tqdm

from recell_train import recell
from recell_train.data import DataError
from recell_train.infer import speech_features, write_bvh
from recell_train.reference import Trained, generate
from recell_train.synth.corpus import frame_rms
from recell_train.synth.motion import FPS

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


def coupling(positions: np.ndarray, wrists: list[int], level: np.ndarray) -> float:
    speed = speeds(positions, wrists).sum(axis=1)
    n = min(len(speed), len(level) - 1)
    smooth = np.ones(15) / 15  # half a second: gesture follows the speech envelope, not each syllable
    a, b = np.convolve(speed[:n], smooth, "same"), np.convolve(level[1 : n + 1], smooth, "same")
    return float(np.corrcoef(a, b)[0, 1])


def evaluate(bundle: Path, genea: Path, limit: int | None = None) -> dict:
    description = json.loads((bundle / "bundle.json").read_text())
    skeleton = description["skeleton"]
    upper, wrists = joint_indices(skeleton, UPPER_BODY), joint_indices(skeleton, WRISTS)
    trained = Trained.load(bundle / "weights.pt")
    clips = sorted((genea / "val" / "wav").glob("*.wav"))[:limit]
    if not clips:
        raise DataError(f"{genea / 'val' / 'wav'}: no held-out clips to evaluate on")
    modes = {"natural": None, "with_transcript": True, "audio_only": False}
    collected = {mode: {"positions": [], "levels": [], "onsets": []} for mode in modes}
    with tempfile.TemporaryDirectory() as scratch:
        for wav in tqdm(clips, desc="evaluate", unit="clip"):
            samples, rate = librosa.load(wav, sr=None, mono=True)
            onsets = librosa.onset.onset_detect(y=samples, sr=rate, units="time")
            for mode, transcript in modes.items():
                if transcript is None:
                    positions = recell.joint_positions(genea / "val" / "bvh" / f"{wav.stem}.bvh")
                else:
                    words = genea / "val" / "tsv" / f"{wav.stem}.tsv" if transcript else None
                    generation = generate(trained, speech_features(bundle, wav, words))
                    out = Path(scratch) / f"{wav.stem}.{mode}.bvh"
                    write_bvh(bundle, generation.poses, out)
                    positions = recell.joint_positions(out)
                collected[mode]["positions"].append(positions)
                collected[mode]["levels"].append(frame_rms(samples, rate, len(positions)))
                collected[mode]["onsets"].append(onsets)
    natural_hist = histogram(np.concatenate([speeds(p, wrists).ravel() for p in collected["natural"]["positions"]]))
    results = {"clips": len(clips), "data": str(genea)}
    for mode, values in collected.items():
        positions, levels, onsets = values["positions"], values["levels"], values["onsets"]
        acc_jerk = np.array([acceleration_and_jerk(p, upper) for p in positions])
        wrist_speeds = np.concatenate([speeds(p, wrists).ravel() for p in positions])
        shifted = levels[1:] + levels[:1]  # clip i's motion against clip i+1's audio
        results[mode] = {
            "acceleration_cm_s2": round(float(acc_jerk[:, 0].mean()), 2),
            "jerk_cm_s3": round(float(acc_jerk[:, 1].mean()), 1),
            "wrist_speed_mean_cm_s": round(float(wrist_speeds.mean()), 2),
            "hellinger_wrist_speed_vs_natural": round(hellinger(histogram(wrist_speeds), natural_hist), 4),
            "beat_consistency": round(
                float(
                    np.mean(
                        [beat_consistency(motion_beats(p, upper), o) for p, o in zip(positions, onsets, strict=True)]
                    )
                ),
                4,
            ),
            "coupling_matched": round(
                float(np.mean([coupling(p, wrists, lv) for p, lv in zip(positions, levels, strict=True)])), 4
            ),
            "coupling_mismatched": round(
                float(np.mean([coupling(p, wrists, lv) for p, lv in zip(positions, shifted, strict=True)])), 4
            ),
        }
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="GENEA-layout folder whose val/ clips to use")
    parser.add_argument("--limit", type=int, help="evaluate on the first N held-out clips only")
    args = parser.parse_args(argv)
    try:
        metrics = evaluate(args.bundle, args.data, args.limit)
    except (DataError, recell.RecellError) as error:
        sys.exit(f"error: {error}")
    (args.bundle / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    print(json.dumps(metrics, indent=2))


if __name__ == "__main__":
    main()
