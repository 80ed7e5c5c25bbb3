"""python -m recell_train.infer --bundle DIR AUDIO.wav [--words TSV] -o OUT.bvh

Reference inference with the PyTorch model of a bundle (its weights.pt): the
speech features come from `recell features` with the bundle's settings,
then recell_train.reference.generate, then `recell bvh-write`. With
--golden DIR it also writes features.npy, latents.npy and poses.npy there, the
golden files the Rust tests compare the server against.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from recell_train import recell
from recell_train.data import DataError
from recell_train.reference import Generation, Trained, generate
from recell_train.train import add_transcript_flag


def speech_features(bundle: Path, audio: Path, words: Path | None) -> np.ndarray:
    """The model's input for a recording: `recell features` with the bundle's settings, plus the transcript flag."""
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "features.npy"
        args = ["features", audio, "--bundle", bundle, "-o", out]
        if words is not None:
            args += ["--words", words]
        recell.run(*args)
        return add_transcript_flag(np.load(out), supplied=words is not None)


def write_bvh(bundle: Path, poses: np.ndarray, output: Path) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        skeleton = Path(scratch) / "skeleton.json"
        skeleton.write_text(json.dumps(json.loads((bundle / "bundle.json").read_text())["skeleton"]))
        pose_path = Path(scratch) / "poses.npy"
        np.save(pose_path, poses.astype(np.float32))
        recell.run("bvh-write", "--skeleton", skeleton, "--pose-features", pose_path, "-o", output)


def save_golden(generation: Generation, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("features", "latents", "poses"):
        np.save(folder / f"{name}.npy", np.ascontiguousarray(getattr(generation, name), dtype=np.float32))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.infer", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--bundle", type=Path, required=True, help="model bundle folder (recell_train.export)")
    parser.add_argument("audio", type=Path, help="WAV file")
    parser.add_argument("--words", type=Path, help="transcript: GENEA .tsv or Praat .TextGrid")
    parser.add_argument("-o", "--output", type=Path, required=True, help="BVH file to write")
    parser.add_argument("--golden", type=Path, help="also write features, latents and poses as .npy here")
    args = parser.parse_args(argv)
    try:
        trained = Trained.load(args.bundle / "weights.pt")
        generation = generate(trained, speech_features(args.bundle, args.audio, args.words))
        write_bvh(args.bundle, generation.poses, args.output)
        if args.golden:
            save_golden(generation, args.golden)
    except (DataError, recell.RecellError) as error:
        sys.exit(f"error: {error}")
    print(f"{len(generation.poses)} frames -> {args.output}", file=sys.stderr)


if __name__ == "__main__":
    main()
