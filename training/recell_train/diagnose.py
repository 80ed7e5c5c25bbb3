"""python -m recell_train.diagnose: why a model moves as little as it does.

`generator`: how much of the synthetic motion the speech determines. For a few
conversations made as the corpus makes them, the motion is drawn several
times with different random draws. What differs between the draws is what
no model can know from the speech. On the wrist positions it reports the
share of variance that the speech determines (1 - the mean variance across
draws / the variance over time), and the mean wrist speed and coupling gain
(`evaluate`) of one draw and of the mean over the draws. The mean is what a
model trained with a squared loss converges to if it hears the speech
perfectly.

`model`: a bundle's reference model on held-out clips of a corpus: running
freely (its own latents fed back) against teacher forcing (the ground
truth's latents fed back), speech against silence at the input, and the
variance of each kept pose channel against the ground truth's. Beside the
ground truth's wrist speed stands that of its own latents decoded by the
model's output path (decoder, overlap averaging, smoothing): the most the
model can move through its auto-encoder.

`bands`: where a bundle's reference model loses the arms' motion. The angular
velocity of the arm and forearm joints on held-out clips is split into
frequency bands; per band it reports the ground truth's share of the power,
the model's power over the truth's, and the share of the truth the model
predicts (1 - error power / truth power, audio only). Beside it, the same
share for a linear baseline: ridge regression from 31 frames of MFCC around
each frame, fitted on training clips. A band the baseline predicts and the
model does not is one the speech determines and training did not learn.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import soundfile
import torch
from scipy.signal import butter, sosfiltfilt
from tqdm import tqdm

from recell_train import data as data_module
from recell_train import recell
from recell_train.evaluate import WRISTS, coupling, joint_indices, speeds
from recell_train.infer import speech_features, write_bvh
from recell_train.reference import Trained, generate
from recell_train.synth.__main__ import DEFAULT_SKELETON
from recell_train.synth.corpus import SAMPLE_RATE, ClipPlan, Conversation, converse, level_db
from recell_train.synth.motion import FPS, Skeleton, animate
from recell_train.synth.tts import Synthesizer
from recell_train.train import add_transcript_flag, triples

Animate = Callable[[Conversation, np.random.Generator], np.ndarray]


def current_animate(skeleton: Skeleton) -> Animate:
    def run(talk: Conversation, rng: np.random.Generator) -> np.ndarray:
        return animate(skeleton, talk.frames, talk.speaker_words, talk.speaker_level_db, talk.partner_words, rng)

    return run


def wrist_positions(channels: np.ndarray, skeleton_path: Path, wrists: list[int], scratch: Path) -> np.ndarray:
    bvh = scratch / "draw.bvh"
    recell.write_bvh(channels, skeleton_path, bvh)
    return recell.joint_positions(bvh)[:, wrists]


def mean_speed(positions: np.ndarray) -> float:
    return float(speeds(positions, list(range(positions.shape[1]))).mean())


def study_generator(clips: int, draws: int, seed: int, animate_draw: Animate, skeleton_path: Path) -> dict:
    skeleton_json = json.loads(skeleton_path.read_text())
    wrists = joint_indices(skeleton_json, WRISTS)
    pair = [0, 1]  # the wrists among the positions kept
    synth, plan = Synthesizer(), ClipPlan(clip_seconds=(40.0, 60.0))
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for index in tqdm(range(clips), desc="generator", unit="clip"):
            talk = converse(np.random.default_rng([seed, index]), synth, plan)
            channels = np.stack([animate_draw(talk, np.random.default_rng([seed, index, k])) for k in range(draws)])
            drawn = np.stack([wrist_positions(c, skeleton_path, wrists, Path(scratch)) for c in channels])
            average = wrist_positions(channels.mean(axis=0), skeleton_path, wrists, Path(scratch))
            within = drawn.var(axis=0).sum(axis=-1).mean()
            total = drawn.var(axis=1).sum(axis=-1).mean()
            level = level_db(talk.audio, SAMPLE_RATE, talk.frames)
            one, mean = coupling(level, drawn[0], pair), coupling(level, average, pair)
            rows.append(
                {
                    "determined_share": 1.0 - within / total,
                    "wrist_speed_one_draw_cm_s": mean_speed(drawn[0]),
                    "wrist_speed_mean_of_draws_cm_s": mean_speed(average),
                    "coupling_gain_one_draw": one["gain"] if one else None,
                    "coupling_gain_mean_of_draws": mean["gain"] if mean else None,
                }
            )
    return {
        "clips": clips,
        "draws": draws,
        **{key: round(float(np.mean([r[key] for r in rows])), 4) for key in rows[0]},
    }


@torch.no_grad()
def teacher_forced(trained: Trained, features: np.ndarray, truth: torch.Tensor) -> np.ndarray:
    """Poses when every step is fed the ground truth's previous latent instead of its own."""
    recell = trained.recell
    padded = torch.from_numpy(np.pad(features, ((recell.past, recell.future), (0, 0))).astype(np.float32))
    encoded = recell.encoder(padded)
    steps = len(features) - 2
    windows = torch.stack([encoded[t : t + recell.window] for t in range(steps)])
    centres = recell.window_centre(windows)
    previous = torch.cat([torch.zeros(1, truth.shape[1]), truth[:-1]])
    return trained.output(trained.recell.step(centres, previous))[1]


def study_model(bundle: Path, genea: Path, limit: int) -> dict:
    trained = Trained.load(bundle / "weights.pt")
    skeleton = json.loads((bundle / "bundle.json").read_text())["skeleton"]
    wrists = joint_indices(skeleton, WRISTS)
    with tempfile.TemporaryDirectory() as scratch_name:
        scratch = Path(scratch_name)
        corpus = data_module.load(data_module.prepare(genea, scratch / "arrays"))
        clips = corpus.split("val")[:limit]
        if not clips:
            raise data_module.DataError(f"{genea}: no val clips")

        def wrist_speed(poses: np.ndarray) -> float:
            write_bvh(bundle, poses, scratch / "poses.bvh")
            return mean_speed(recell.joint_positions(scratch / "poses.bvh")[:, wrists])

        speeds_row, ratios = [], []
        for clip in tqdm(clips, desc="model", unit="clip"):
            wav = genea / "val" / "wav" / f"{clip.name}.wav"
            features = speech_features(bundle, wav, genea / "val" / "tsv" / f"{clip.name}.tsv")
            audio_only = speech_features(bundle, wav, None)
            silent_wav = scratch / "silence.wav"
            soundfile.write(silent_wav, np.zeros(int(len(features) / 30 * SAMPLE_RATE), np.float32), SAMPLE_RATE)
            silence = speech_features(bundle, silent_wav, None)
            truth_unit = trained.codec.encode(clip.pose)
            truth_latents = trained.ae.encode(torch.from_numpy(triples(truth_unit)))
            free = generate(trained, features)
            forced = teacher_forced(trained, features, truth_latents)
            variance_ratio = free.unit_poses.var(axis=0) / np.maximum(truth_unit.var(axis=0), 1e-9)
            speeds_row.append(
                {
                    "ground_truth": wrist_speed(clip.pose),
                    "auto_encoded": wrist_speed(trained.output(truth_latents)[1]),
                    "free_running": wrist_speed(free.poses),
                    "teacher_forced": wrist_speed(forced),
                    "audio_only": wrist_speed(generate(trained, audio_only).poses),
                    "silence": wrist_speed(generate(trained, silence).poses),
                }
            )
            ratios.append({"median": float(np.median(variance_ratio)), "mean": float(variance_ratio.mean())})
    return {"clips": len(clips), "wrist_speed_cm_s": column_means(speeds_row), "variance_ratio": column_means(ratios)}


BANDS_HZ = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0))
ARM_JOINTS = ("b_l_arm", "b_r_arm", "b_l_forearm", "b_r_forearm")
LINEAR_HALF_WINDOW = 15  # MFCC frames either side of a frame that the linear baseline reads
LINEAR_PENALTY = 10.0  # its ridge penalty, on standardised features


def band_pass(values: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    """(frames, channels) filtered to `band` in Hz, forward and backward so without delay."""
    low, high = band
    if low == 0:
        sos = butter(4, high, "lowpass", fs=FPS, output="sos")
    else:
        sos = butter(4, [low, high], "bandpass", fs=FPS, output="sos")
    return sosfiltfilt(sos, values, axis=0)


def lagged(frames: np.ndarray, half: int) -> np.ndarray:
    """(n, c) -> (n, (2 half + 1) c + 1): every frame beside the `half` frames either side of it
    (the edges repeated), and a constant."""
    n = len(frames)
    padded = np.pad(frames, ((half, half), (0, 0)), mode="edge")
    return np.concatenate([padded[k : k + n] for k in range(2 * half + 1)] + [np.ones((n, 1))], axis=1)


class LinearBaseline:
    """Ridge regression from a window of standardised MFCC frames to per-frame targets."""

    def __init__(self, mfcc: list[np.ndarray], targets: list[np.ndarray], half: int = LINEAR_HALF_WINDOW) -> None:
        stacked = np.concatenate(mfcc)
        self.mean, self.std, self.half = stacked.mean(axis=0), stacked.std(axis=0) + 1e-6, half
        gram, cross = 0.0, 0.0
        for frames, target in zip(mfcc, targets, strict=True):
            design = self.design(frames)
            gram, cross = gram + design.T @ design, cross + design.T @ target
        self.weights = np.linalg.solve(gram + LINEAR_PENALTY * np.eye(len(gram)), cross)

    def design(self, mfcc: np.ndarray) -> np.ndarray:
        return lagged((mfcc - self.mean) / self.std, self.half)

    def predict(self, mfcc: np.ndarray) -> np.ndarray:
        return self.design(mfcc) @ self.weights


def explained_share(truth: list[np.ndarray], predicted: list[np.ndarray]) -> float:
    """1 - error power / truth power, over all the clips together."""
    error = sum(float(((p - t) ** 2).sum()) for t, p in zip(truth, predicted, strict=True))
    return 1.0 - error / sum(float((t**2).sum()) for t in truth)


def study_bands(bundle: Path, genea: Path, limit: int, fit_clips: int) -> dict:
    trained = Trained.load(bundle / "weights.pt")
    normalised = "level" in json.loads((bundle / "bundle.json").read_text())["audio"]
    with tempfile.TemporaryDirectory() as scratch:
        corpus = data_module.load(data_module.prepare(genea, Path(scratch) / "arrays", normalised))
    held_out, fitted = corpus.split("val")[:limit], corpus.split("trn")[:fit_clips]
    if not held_out:
        raise data_module.DataError(f"{genea}: no val clips")
    columns = corpus.mfcc_columns
    arms = [i for i, name in enumerate(corpus.manifest["pose_channels"]) if name.split(".")[0] in ARM_JOINTS]

    def velocity(poses: np.ndarray) -> np.ndarray:
        return np.diff(poses[:, arms], axis=0) * FPS

    def in_bands(poses: np.ndarray) -> list[np.ndarray]:
        moving = velocity(poses)
        return [band_pass(moving, band) for band in BANDS_HZ]

    def audio_only(clip: data_module.ClipArrays) -> np.ndarray:
        speech = clip.speech.copy()
        speech[:, columns:] = 0.0
        return add_transcript_flag(speech, supplied=False)

    baseline = LinearBaseline(
        [c.speech[1:, :columns] for c in fitted], [np.concatenate(in_bands(c.pose), axis=1) for c in fitted]
    )
    truth = [in_bands(c.pose) for c in held_out]
    model = [in_bands(generate(trained, audio_only(c)).poses) for c in tqdm(held_out, desc="bands", unit="clip")]
    linear = [np.split(baseline.predict(c.speech[1:, :columns]), len(BANDS_HZ), axis=1) for c in held_out]
    power = [sum(float((clip[b] ** 2).sum()) for clip in truth) for b in range(len(BANDS_HZ))]
    rows = []
    for b, band in enumerate(BANDS_HZ):
        rows.append(
            {
                "band_hz": list(band),
                "truth_share": round(power[b] / sum(power), 4),
                "model_power_ratio": round(sum(float((clip[b] ** 2).sum()) for clip in model) / power[b], 4),
                "model_explained": round(explained_share([t[b] for t in truth], [m[b] for m in model]), 4),
                "linear_explained": round(explained_share([t[b] for t in truth], [p[b] for p in linear]), 4),
            }
        )
    return {"clips": len(held_out), "fitted_on": len(fitted), "channels": len(arms), "bands": rows}


def column_means(rows: list[dict]) -> dict:
    return {key: round(float(np.mean([r[key] for r in rows])), 4) for key in rows[0]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.diagnose",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", required=True)
    generator = commands.add_parser("generator", help="how much of the synthetic motion the speech determines")
    generator.add_argument("--clips", type=int, default=6)
    generator.add_argument("--draws", type=int, default=8)
    generator.add_argument("--seed", type=int, default=99)
    generator.add_argument("--skeleton", type=Path, default=DEFAULT_SKELETON)
    model = commands.add_parser("model", help="a bundle on held-out clips: free running, teacher forced, silence")
    model.add_argument("--bundle", type=Path, required=True)
    model.add_argument("--data", type=Path, required=True, help="GENEA-layout corpus with val/ clips")
    model.add_argument("--limit", type=int, default=6)
    bands = commands.add_parser("bands", help="a bundle and a linear baseline on the arms' motion, by frequency")
    bands.add_argument("--bundle", type=Path, required=True)
    bands.add_argument("--data", type=Path, required=True, help="GENEA-layout corpus or `recell dataset` output")
    bands.add_argument("--limit", type=int, default=8, help="held-out clips to score")
    bands.add_argument("--fit-clips", type=int, default=80, help="training clips the linear baseline is fitted on")
    args = parser.parse_args(argv)
    try:
        if args.command == "generator":
            skeleton = Skeleton.load(args.skeleton)
            result = study_generator(args.clips, args.draws, args.seed, current_animate(skeleton), args.skeleton)
        elif args.command == "bands":
            result = study_bands(args.bundle, args.data, args.limit, args.fit_clips)
        else:
            result = study_model(args.bundle, args.data, args.limit)
    except (data_module.DataError, recell.RecellError) as error:
        sys.exit(f"error: {error}")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
