"""python -m recell_train.epochs RUN --speech DIR: every saved ReCell epoch of
a training run on a folder of speech recordings without motion, audio only, to
choose the epoch to bundle (`python -m recell_train.export RUN --epoch N`).

The run's kept epoch is the one its free-running check on the synthetic
held-out clips chose; on real voices another epoch may follow the speech
better. For each epoch this reports what `evaluate --speech` reports over all
recordings (coupling gain with its standard error across recordings, wrist
speed while talking over all their frames, the longest frozen stretch, jerk),
the mean of the recordings' own wrist speeds while talking (so that a long
recording does not outweigh the others), and each recording's figures.

With --against BUNDLE (for instance the shipped default), that bundle runs on
the same recordings too, and each epoch's coupling gain is compared with it
recording by recording: the mean paired difference, its standard error, and
on how many recordings the epoch is higher. The recordings' features are
computed once, with the settings of the run's own bundle (exported to a
scratch folder first).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from recell_train import recell
from recell_train.data import DataError
from recell_train.evaluate import Generator, speech_recordings, standard_error, summary, unscripted_recording
from recell_train.export import export, with_epoch
from recell_train.reference import Trained
from recell_train.train import saved_epochs

PER_RECORDING = ("coupling_gain", "wrist_speed_speaking_cm_s", "frozen_longest_s", "wrist_jerk_cm_s3")


def recordings_of(folder: Path) -> dict[str, dict]:
    """Each recording's loudness, onsets and talking frames, by file name."""
    return {wav.name: {**unscripted_recording(wav), "path": wav} for wav in speech_recordings(folder)}


def scored(generator: Generator, audio: dict[str, dict], features: dict[str, np.ndarray]) -> dict:
    """One model's motion on every recording, over all and per recording."""
    items = {name: {"positions": generator.positions(features[name]), **audio[name]} for name in audio}
    per_recording = {name: _per_recording(generator, item) for name, item in items.items()}
    speeds = [figures["wrist_speed_speaking_cm_s"] for figures in per_recording.values()]
    return {
        "audio_only": summary(list(items.values()), None, generator.wrists, generator.upper),
        "wrist_speed_speaking_recording_mean_cm_s": round(float(np.mean([s for s in speeds if s is not None])), 2),
        "per_recording": per_recording,
    }


def _per_recording(generator: Generator, item: dict) -> dict:
    figures = summary([item], None, generator.wrists, generator.upper)
    return {key: figures[key] for key in PER_RECORDING}


def paired(epoch: dict, baseline: dict) -> dict | None:
    """The epoch's coupling gain minus the baseline's, over the recordings where both have one."""
    differences = [
        figures["coupling_gain"] - baseline["per_recording"][name]["coupling_gain"]
        for name, figures in epoch["per_recording"].items()
        if figures["coupling_gain"] is not None and baseline["per_recording"][name]["coupling_gain"] is not None
    ]
    if not differences:
        return None
    error = standard_error(differences)
    return {
        "mean": round(float(np.mean(differences)), 4),
        "standard_error": None if error is None else round(error, 4),
        "higher_on": sum(d > 0 for d in differences),
        "recordings": len(differences),
    }


def study_epochs(run: Path, folder: Path, epochs: list[int] | None = None, against: Path | None = None) -> dict:
    audio = recordings_of(folder)
    chosen = epochs or saved_epochs(run)
    if not chosen:
        raise DataError(f"{run}: no saved ReCell epochs (RUN/epochs/recell-NN.pt)")
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        own = export(run, scratch / "bundle")
        generator = Generator(own, scratch)
        features = {name: generator.features(item["path"], None) for name, item in audio.items()}
        results: dict = {
            "run": str(run),
            "speech": str(folder),
            "kept_epoch": generator.trained.weights["provenance"]["selected_epoch"]["epoch"],
            "epochs": {},
        }
        baseline = None
        if against is not None:
            other = Generator(against, scratch)
            other_features = {name: other.features(item["path"], None) for name, item in audio.items()}
            baseline = {"bundle": str(against), **scored(other, audio, other_features)}
            results["against"] = baseline
        weights = torch.load(run / "weights.pt", weights_only=False)
        for epoch in tqdm(chosen, desc="epochs", unit="epoch"):
            generator.trained = Trained.from_weights(with_epoch(weights, run, epoch))
            figures = scored(generator, audio, features)
            if baseline is not None:
                figures["paired_gain_against"] = paired(figures, baseline)
            results["epochs"][str(epoch)] = figures
    return results


def table(results: dict) -> str:
    """One line per epoch (and one for the bundle compared with), as training/README.md's run tables give them."""
    lines = ["  epoch  gain ± s.e.     paired ± s.e. (higher on)  wrist cm/s  frozen s  wrist jerk"]
    rows = [("against", results["against"])] if "against" in results else []
    for name, figures in [*rows, *results["epochs"].items()]:
        overall = figures["audio_only"]
        lines.append(
            f"{name:>7}  {_number(overall['coupling_gain'])} ± {_number(overall['coupling_gain_standard_error'])}"
            f"  {_paired_text(figures.get('paired_gain_against')):<25}"
            f"  {figures['wrist_speed_speaking_recording_mean_cm_s']:>10.1f}  {overall['frozen_longest_s']:>8.2f}"
            f"  {overall['wrist_jerk_cm_s3']:>10,.0f}" + ("  (kept)" if name == str(results["kept_epoch"]) else "")
        )
    return "\n".join(lines)


def _paired_text(pair: dict | None) -> str:
    if pair is None:
        return ""
    return f"{pair['mean']:+.3f} ± {_number(pair['standard_error'])} ({pair['higher_on']}/{pair['recordings']})"


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.epochs", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path, help="a finished training run folder")
    parser.add_argument("--speech", type=Path, required=True, help="folder of speech recordings without motion")
    parser.add_argument("--epochs", help="comma-separated epochs (default: every saved one)")
    parser.add_argument("--against", type=Path, help="a bundle to compare each epoch with, recording by recording")
    parser.add_argument("--out", type=Path, help="JSON file to write")
    args = parser.parse_args(argv)
    try:
        epochs = [int(part) for part in args.epochs.split(",")] if args.epochs else None
    except ValueError:
        sys.exit(f"error: --epochs {args.epochs!r}: expected comma-separated epoch numbers, e.g. 3,4,7")
    try:
        results = study_epochs(args.run, args.speech, epochs, args.against)
    except (DataError, recell.RecellError) as error:
        sys.exit(f"error: {error}")
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))


if __name__ == "__main__":
    main()
