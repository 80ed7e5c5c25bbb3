"""recell_train.mix: several corpora as one GENEA-layout folder of links, and its model-card description."""

from __future__ import annotations

import json

import pytest

from recell_train.card import corpus_section
from recell_train.mix import MixError, mix
from recell_train.mix import main as mix_main


def clip_names(folder, split, kind):
    return sorted(path.name for path in (folder / split / kind).iterdir())


@pytest.fixture
def second(tiny_corpus, tmp_path):
    """The tiny corpus again, as a folder named v7."""
    link = tmp_path / "v7"
    link.symlink_to(tiny_corpus)
    return link


def test_a_mix_links_every_clip_of_both_corpora_under_names_that_do_not_collide(tiny_corpus, second, tmp_path):
    out = tmp_path / "mixed"
    summary = mix([tiny_corpus, second], out)
    for split in ("trn", "val"):
        for kind in ("wav", "tsv", "bvh"):
            own = clip_names(tiny_corpus, split, kind)
            assert clip_names(out, split, kind) == sorted(own + [f"v7_{name}" for name in own])
    first_wav = sorted((tiny_corpus / "val" / "wav").iterdir())[0]
    assert (out / "val" / "wav" / f"v7_{first_wav.name}").resolve() == first_wav.resolve()
    own = json.loads((tiny_corpus / "corpus.json").read_text())
    assert json.loads((out / "corpus.json").read_text()) == summary
    assert summary["clips"] == 2 * own["clips"] and summary["hours"] == pytest.approx(2 * own["hours"], abs=1e-3)
    assert [part["seed"] for part in summary["parts"]] == [own["seed"], own["seed"]]
    assert summary["real_recordings"] == sorted(own["real_recordings"])
    assert {clip["name"] for clip in summary["clip_list"]} == {
        prefix + clip["name"] for clip in own["clip_list"] for prefix in ("", "v7_")
    }


def test_the_card_describes_a_mix_corpus_by_corpus(tiny_corpus, second, tmp_path):
    summary = mix([tiny_corpus, second], tmp_path / "mixed")
    own = json.loads((tiny_corpus / "corpus.json").read_text())
    text = corpus_section(summary)
    assert text.startswith(f"- 2 synthetic corpora together (`python -m recell_train.mix`), {summary['hours']} h:")
    assert "  - corpus 1:" in text and "  - corpus 2:" in text
    assert text.count(f"    - {own['clips']} clips (") == 2
    assert corpus_section(own).startswith(f"- {own['clips']} clips (")


def test_what_cannot_be_mixed_is_named(tiny_corpus, second, tmp_path):
    with pytest.raises(MixError, match="at least two"):
        mix([tiny_corpus], tmp_path / "one")
    with pytest.raises(MixError, match=f"{tmp_path}: no corpus.json"):
        mix([tiny_corpus, tmp_path], tmp_path / "none")
    no_motion = tmp_path / "no-motion"
    (no_motion / "trn" / "wav").mkdir(parents=True)
    (no_motion / "corpus.json").write_text("{}")
    with pytest.raises(MixError, match=f"{no_motion}: no trn/tsv/ folder"):
        mix([tiny_corpus, no_motion], tmp_path / "partial")
    assert not (tmp_path / "partial").exists()
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "file").write_text("")
    with pytest.raises(MixError, match="exists and is not empty"):
        mix([tiny_corpus, second], taken)
    with pytest.raises(SystemExit, match="error: .*exists and is not empty"):
        mix_main(["--out", str(taken), str(tiny_corpus), str(second)])
    with pytest.raises(MixError, match="two corpora are folders named 'v7'"):
        mix([tiny_corpus, second, second], tmp_path / "twice")
