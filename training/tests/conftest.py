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


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory, skeleton_path) -> Path:
    out = tmp_path_factory.mktemp("corpus")
    synth_main(
        [
            "--out",
            str(out),
            "--hours",
            "0.012",
            "--clip-seconds",
            "12",
            "16",
            "--val-fraction",
            "0.34",
            "--jobs",
            "2",
            "--seed",
            "7",
            "--skeleton",
            str(skeleton_path),
        ]
    )
    return out
