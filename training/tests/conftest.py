"""Shared fixtures: the GENEA skeleton and a tiny synthetic corpus made once."""

from __future__ import annotations

from pathlib import Path

import pytest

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
