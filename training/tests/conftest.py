"""Shared fixtures: the GENEA skeleton, a tiny synthetic corpus made once, and
where a real recording's transcript has words."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recell_train import recell
from recell_train.synth.__main__ import DEFAULT_SKELETON
from recell_train.synth.__main__ import main as synth_main


@pytest.fixture(scope="session")
def skeleton_path() -> Path:
    assert DEFAULT_SKELETON.is_file(), f"the tests need {DEFAULT_SKELETON}"
    return DEFAULT_SKELETON


def make_tiny_corpus(out: Path, skeleton: Path, jobs: int) -> Path:
    """About a minute of synthetic corpus, trn and val, always the same for the same seed."""
    arguments = {
        "--out": out,
        "--hours": 0.017,
        "--val-fraction": 0.34,
        "--jobs": jobs,
        "--seed": 7,
        "--real-share": 0.34,  # the first training clip: a real voice speaks, with no transcript
        "--reverb-share": 0.5,
        "--skeleton": skeleton,
    }
    synth_main([str(part) for pair in arguments.items() for part in pair] + ["--clip-seconds", "12", "16"])
    return out


@pytest.fixture(scope="session")
def tiny_corpus_maker(skeleton_path):
    return lambda out, jobs=2: make_tiny_corpus(out, skeleton_path, jobs)


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory, tiny_corpus_maker) -> Path:
    return tiny_corpus_maker(tmp_path_factory.mktemp("corpus"))


ROOT = Path(__file__).resolve().parents[2]
MFCC_COLUMNS = 26


def frames_in_words(wav: Path, transcript: Path, scratch: Path) -> np.ndarray:
    """(frames,) True at 30 fps inside the transcript's words, as `recell features` spreads them
    over the text columns."""
    features = scratch / f"{wav.stem}-features.npy"
    vocab = ROOT / "models" / "default" / "vocab.json"
    recell.run("features", wav, "--vocab", vocab, "--words", transcript, "-o", features)
    return np.load(features)[:, MFCC_COLUMNS:].any(axis=1)
