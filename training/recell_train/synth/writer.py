"""Worker processes of the corpus generator: each holds its own TTS engines
(espeak-ng keeps global state) and writes whole clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile

from recell_train import recell

from .corpus import SAMPLE_RATE, ClipPlan, make_clip
from .motion import Skeleton
from .tts import Synthesizer

_worker: dict = {}


def init_worker(skeleton_path: str, plan: ClipPlan) -> None:
    _worker["synth"] = Synthesizer()
    _worker["skeleton"] = Skeleton.load(Path(skeleton_path))
    _worker["skeleton_path"] = Path(skeleton_path)
    _worker["plan"] = plan


def write_clip(job: tuple[Path, str, str, int, int]) -> dict:
    out, split, name, seed, index = job
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0 if split == "trn" else 1, index]))
    clip = make_clip(rng, _worker["synth"], _worker["skeleton"], _worker["plan"])
    folder = out / split
    soundfile.write(folder / "wav" / f"{name}.wav", clip.audio, SAMPLE_RATE, subtype="PCM_16")
    rows = "".join(f"{w.start:.4f}\t{w.end:.4f}\t{w.text}\n" for w in clip.words)
    (folder / "tsv" / f"{name}.tsv").write_text(rows)
    recell.write_bvh(clip.channels, _worker["skeleton_path"], folder / "bvh" / f"{name}.bvh")
    return {"split": split, "name": name, "seconds": round(clip.seconds, 2), **clip.info}
