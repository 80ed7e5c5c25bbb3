"""The committed default bundle (models/default): valid against the schema,
its graphs equal to its PyTorch weights on real speech, and its model card
present with the metrics it was evaluated with."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema

from recell_train.export import FREE_RUNNING_TOLERANCE, PARITY_TOLERANCE, parity
from recell_train.infer import speech_features
from recell_train.reference import Trained

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "models" / "default"
SPEECH = ROOT / "tests" / "data" / "speech"


def test_default_bundle_matches_the_schema():
    schema = json.loads((ROOT / "training" / "bundle.schema.json").read_text())
    jsonschema.validate(json.loads((BUNDLE / "bundle.json").read_text()), schema, cls=jsonschema.Draft202012Validator)


def test_default_bundle_graphs_equal_its_weights_on_real_speech():
    trained = Trained.load(BUNDLE / "weights.pt")
    for words in (SPEECH / "mary.TextGrid", None):
        features = speech_features(BUNDLE, SPEECH / "mary.wav", words)
        result = parity(trained, BUNDLE, features)
        assert result["same_inputs"] < PARITY_TOLERANCE, result
        assert result["free_running"] < FREE_RUNNING_TOLERANCE, result


def test_default_bundle_is_small_and_documented():
    assert sum(f.stat().st_size for f in BUNDLE.iterdir()) < 20 * 2**20
    card = (BUNDLE / "MODEL_CARD.md").read_text()
    metrics = json.loads((BUNDLE / "metrics.json").read_text())
    assert "synthetic" in card.lower()
    assert str(metrics["with_transcript"]["jerk_cm_s3"]) in card
