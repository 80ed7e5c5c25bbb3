"""Worker processes of the corpus generator: each holds its own TTS engines
(espeak-ng keeps global state) and the real recordings, and writes whole
clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile

from recell_train import recell

from .corpus import SAMPLE_RATE, ClipPlan, make_clip
from .motion import Skeleton
from .real import RealSpeech
from .tts import Synthesizer

# The GENEA layout a corpus is written in: split folders, each with a folder per kind of clip file.
SPLITS = ("trn", "val")
KINDS = ("wav", "tsv", "bvh")

_worker: dict = {}


def init_worker(skeleton_path: str, plan: ClipPlan) -> None:
    _worker["synth"] = Synthesizer()
    _worker["skeleton"] = Skeleton.load(Path(skeleton_path))
    _worker["skeleton_path"] = Path(skeleton_path)
    _worker["plan"] = plan
    _worker["real"] = RealSpeech(plan.real_speech) if plan.real_share > 0 else None


def speaks_real(split: str, seed: int, index: int, plan: ClipPlan) -> bool:
    """Whether a training clip's speaker is a real recording, drawn apart from the clip's own draws
    so that the TTS clips are the same whatever the share. Held-out clips are all TTS: the real
    recordings are few, and a held-out clip would hear the same voices as training."""
    draw = np.random.default_rng(np.random.SeedSequence([seed, 2, index])).random()
    return split == "trn" and draw < plan.real_share


def write_clip(job: tuple[Path, str, str, int, int]) -> dict:
    out, split, name, seed, index = job
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0 if split == "trn" else 1, index]))
    plan = _worker["plan"]
    real = _worker["real"] if speaks_real(split, seed, index, plan) else None
    clip = make_clip(rng, _worker["synth"], _worker["skeleton"], plan, real)
    folder = out / split
    soundfile.write(folder / "wav" / f"{name}.wav", clip.audio, SAMPLE_RATE, subtype="PCM_16")
    # A real recording's clip has no transcript: an empty one, which training reads as none.
    rows = "".join(f"{w.start:.4f}\t{w.end:.4f}\t{w.text}\n" for w in clip.words) if clip.transcribed else ""
    (folder / "tsv" / f"{name}.tsv").write_text(rows)
    recell.write_bvh(clip.channels, _worker["skeleton_path"], folder / "bvh" / f"{name}.bvh")
    return {"split": split, "name": name, "seconds": round(clip.seconds, 2), **clip.info}
