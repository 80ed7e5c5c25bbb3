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
variance of each kept pose channel against the ground truth's.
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
from tqdm import tqdm

from recell_train import data as data_module
from recell_train import recell
from recell_train.evaluate import WRISTS, coupling, joint_indices, speeds
from recell_train.infer import speech_features, write_bvh
from recell_train.reference import Trained, generate, overlap_average
from recell_train.synth.__main__ import DEFAULT_SKELETON
from recell_train.synth.corpus import SAMPLE_RATE, ClipPlan, Conversation, converse, level_db
from recell_train.synth.motion import Skeleton, animate
from recell_train.synth.tts import Synthesizer
from recell_train.train import triples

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
    latents = trained.recell.step(centres, previous)
    unit = overlap_average(trained.ae.decode(latents).numpy())
    smoothed = trained.smoothing.apply(unit)
    return trained.codec.decode(smoothed)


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
                    "free_running": wrist_speed(free.poses),
                    "teacher_forced": wrist_speed(forced),
                    "audio_only": wrist_speed(generate(trained, audio_only).poses),
                    "silence": wrist_speed(generate(trained, silence).poses),
                }
            )
            ratios.append({"median": float(np.median(variance_ratio)), "mean": float(variance_ratio.mean())})
    return {"clips": len(clips), "wrist_speed_cm_s": column_means(speeds_row), "variance_ratio": column_means(ratios)}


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
    args = parser.parse_args(argv)
    try:
        if args.command == "generator":
            skeleton = Skeleton.load(args.skeleton)
            result = study_generator(args.clips, args.draws, args.seed, current_animate(skeleton), args.skeleton)
        else:
            result = study_model(args.bundle, args.data, args.limit)
    except (data_module.DataError, recell.RecellError) as error:
        sys.exit(f"error: {error}")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
