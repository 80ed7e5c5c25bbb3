"""The committed bundles (models/default, models/low-latency): each valid against the schema, its graphs
equal to its PyTorch weights on real speech, and its model card present with the metrics it was evaluated
with and the latency its window and smoothing give."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest

from recell_train import recell
from recell_train.export import FREE_RUNNING_TOLERANCE, PARITY_TOLERANCE, parity
from recell_train.infer import speech_features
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
