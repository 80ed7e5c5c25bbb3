"""The committed bundles (models/default, models/low-latency): each valid against the schema, its graphs
equal to its PyTorch weights on real speech, and its model card present with the metrics it was evaluated
with and the latency its window and smoothing give."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jsonschema
import pytest

from recell_train import recell
from recell_train.card import (
    LIMITS_HEADING,
    LOOKAHEAD_HEADING,
    REAL_VOICES_HEADING,
    SPEECH_EVALUATIONS,
    update_lookahead,
    update_real_voices,
)
from recell_train.export import FREE_RUNNING_TOLERANCE, PARITY_TOLERANCE, parity
from recell_train.infer import speech_features
from recell_train.latency import table
from recell_train.reference import Trained

ROOT = Path(__file__).resolve().parents[2]
BUNDLES = [ROOT / "models" / name for name in ("default", "low-latency")]
SPEECH = ROOT / "tests" / "data" / "speech"


@pytest.fixture(params=BUNDLES, ids=lambda bundle: bundle.name)
def bundle(request) -> Path:
    return request.param


def test_the_bundle_matches_the_schema(bundle):
    schema = json.loads((ROOT / "training" / "bundle.schema.json").read_text())
    jsonschema.validate(json.loads((bundle / "bundle.json").read_text()), schema, cls=jsonschema.Draft202012Validator)


def test_the_bundle_graphs_equal_its_weights_on_real_speech(bundle):
    trained = Trained.load(bundle / "weights.pt")
    for words in (SPEECH / "mary.TextGrid", None):
        features = speech_features(bundle, SPEECH / "mary.wav", words)
        result = parity(trained, bundle, features)
        assert result["same_inputs"] < PARITY_TOLERANCE, result
        assert result["free_running"] < FREE_RUNNING_TOLERANCE, result


def test_the_bundle_is_small_and_documented(bundle):
    assert sum(f.stat().st_size for f in bundle.iterdir()) < 20 * 2**20
    card = (bundle / "MODEL_CARD.md").read_text()
    metrics = json.loads((bundle / "metrics.json").read_text())
    assert "synthetic" in card.lower()
    assert str(metrics["with_transcript"]["jerk_cm_s3"]) in card
    timing = recell.bundle_timing(bundle)
    assert f"leaves {timing['latency_frames']} frames ({timing['latency_ms']:.0f} ms)" in card
    for name, _ in SPEECH_EVALUATIONS:
        if (bundle / name).is_file():
            assert f"(`{name}` beside this card holds every recording's figures)" in card


def test_the_latency_table_scales_each_bundle_by_the_clips_it_was_evaluated_on(tmp_path):
    bundles = [tmp_path / bundle.name for bundle in BUNDLES]
    for shipped, copy in zip(BUNDLES, bundles, strict=True):
        shutil.copytree(shipped, copy)
    metrics = json.loads((bundles[1] / "metrics.json").read_text())
    metrics["natural"] = {**metrics["natural"], "jerk_cm_s3": 1234.5}  # as if from another corpus's clips
    (bundles[1] / "metrics.json").write_text(json.dumps(metrics))
    naturals = [json.loads((bundle / "metrics.json").read_text())["natural"] for bundle in bundles]
    truth = [line for line in table(bundles).splitlines() if line.startswith("| ground truth")]
    assert [line.split(" | ")[0] for line in truth] == [
        "| ground truth of the held-out clips of `default`",
        "| ground truth of the held-out clips of `low-latency`",
    ]
    for line, natural in zip(truth, naturals, strict=True):
        assert f"| {natural['jerk_cm_s3']:g} |" in line
    (alone,) = [line for line in table(bundles[:1] * 2).splitlines() if line.startswith("| ground truth")]
    assert alone.startswith("| ground truth of the held-out clips | ")


def test_a_cards_latency_section_is_rewritten_alone(tmp_path):
    bundle = tmp_path / "default"
    shutil.copytree(BUNDLES[0], bundle)
    card = (bundle / "MODEL_CARD.md").read_text()
    table_file = tmp_path / "table.md"
    table_file.write_text(table(BUNDLES))
    update_lookahead(bundle, table_file)
    updated = (bundle / "MODEL_CARD.md").read_text()
    before, after = card.split(LOOKAHEAD_HEADING)[0], card.split(LIMITS_HEADING)[1]
    assert updated.startswith(before + LOOKAHEAD_HEADING) and updated.endswith(LIMITS_HEADING + after)
    section = updated[len(before) : -len(after)]
    timing = recell.bundle_timing(bundle)
    assert f"leaves {timing['latency_frames']} frames ({timing['latency_ms']:.0f} ms)" in section
    assert table_file.read_text().strip() in section


def test_a_cards_real_voices_section_is_rewritten_alone(tmp_path):
    bundle = tmp_path / "default"
    shutil.copytree(BUNDLES[0], bundle)
    card = (bundle / "MODEL_CARD.md").read_text()
    speech = json.loads((bundle / "speech-metrics.json").read_text())
    speech["audio_only"]["wrist_speed_speaking_cm_s"] = 123.45  # as if evaluated again
    (bundle / "speech-metrics.json").write_text(json.dumps(speech))
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (corpus / "corpus.json").write_text(json.dumps({"real_recordings": []}))
    update_real_voices(bundle, corpus)
    updated = (bundle / "MODEL_CARD.md").read_text()
    before, after = card.split(REAL_VOICES_HEADING)[0], card.split(LOOKAHEAD_HEADING)[1]
    assert updated.startswith(before + REAL_VOICES_HEADING) and updated.endswith(LOOKAHEAD_HEADING + after)
    section = updated[len(before) : -len(after)]
    assert "| 123.45 |" in section and "which the model never heard" in section
