"""`recell_train.voices` keeps only files whose hashes it recorded, under their stored names.
The download itself needs the package index, so these tests build small sdists of their own."""

from __future__ import annotations

import hashlib
import io
import tarfile
from pathlib import Path

import pytest

from recell_train import voices


def sdist_with(tmp_path: Path, files: dict[str, bytes]) -> Path:
    path = tmp_path / "pyannote_audio-4.2.0.tar.gz"
    with tarfile.open(path, "w:gz") as archive:
        for name, content in files.items():
            member = tarfile.TarInfo(f"pyannote_audio-4.2.0/tests/data/{name}")
            member.size = len(content)
            archive.addfile(member, io.BytesIO(content))
    return path


def digest(content: bytes) -> str:
    return hashlib.sha256(content).hexdigest()


def test_an_sdist_that_is_not_the_recorded_one_is_refused(tmp_path):
    sdist = sdist_with(tmp_path, {"dev00.wav": b"RIFF"})
    with pytest.raises(voices.VoicesError, match="is not the recorded"):
        voices.extract_excerpts(sdist, tmp_path)


def test_excerpts_are_stored_under_their_names_and_each_is_checked(tmp_path, monkeypatch):
    files = {"trñ00.wav": b"first", "dev00.wav": b"second"}
    sdist = sdist_with(tmp_path, files)
    monkeypatch.setattr(voices, "SDIST_SHA256", digest(sdist.read_bytes()))
    recorded = {"trñ00.wav": digest(b"first"), "dev00.wav": digest(b"other")}
    monkeypatch.setattr(voices, "EXCERPTS", recorded)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(voices.VoicesError, match=r"tests/data/dev00.wav has SHA-256"):
        voices.extract_excerpts(sdist, out)
    assert (out / "trn00.wav").read_bytes() == b"first"
    assert not (out / "dev00.wav").exists()
