"""proto/ from a third-party client's side: the example messages match the JSON Schemas, and a real
`recell serve` session, driven by Python's `websockets` from nothing but PROTOCOL.md, sends only
messages that match them, with the documented close codes."""

from __future__ import annotations

import json
import re
import signal
import subprocess
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import soundfile
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from recell_train.recell import binary

ROOT = Path(__file__).resolve().parents[2]
PROTO = ROOT / "proto"
SPEECH = ROOT / "tests" / "data" / "speech"


def schema(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads((PROTO / "schemas" / f"{name}.schema.json").read_text()))


def validate_server_message(message: dict) -> None:
    schema(f"server-{message['type']}").validate(message)


def test_schemas_are_valid_schemas():
    for path in (PROTO / "schemas").glob("*.schema.json"):
        jsonschema.Draft202012Validator.check_schema(json.loads(path.read_text()))


@pytest.mark.parametrize(
    "example",
    ["start.json", "start-all-options.json", "start-target.json", "start-target-inline.json", "words.json", "end.json"],
)
def test_client_examples_match_their_schema(example):
    message = json.loads((PROTO / "examples" / example).read_text())
    schema(f"client-{message['type']}").validate(message)


@pytest.mark.parametrize("example", sorted(p.name for p in (PROTO / "examples" / "server").glob("*.json")))
def test_server_examples_match_their_schema(example):
    validate_server_message(json.loads((PROTO / "examples" / "server" / example).read_text()))


@pytest.fixture(scope="module")
def server():
    """`recell serve` on a free port; the URL is read from the line it prints."""
    process = subprocess.Popen(
        [str(binary()), "serve", "--addr", "127.0.0.1:0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    line = process.stdout.readline()
    match = re.search(r"ws://\S+/v1/stream", line)
    assert match, f"no stream URL in {line!r}"
    yield match.group(0), process
    if process.poll() is None:
        process.kill()


def received_until_close(ws) -> tuple[list[dict], int]:
    messages = []
    try:
        while True:
            messages.append(json.loads(ws.recv(timeout=60)))
    except ConnectionClosed as closed:
        return messages, closed.rcvd.code


def test_a_session_sends_only_schema_valid_messages(server):
    url, _ = server
    samples, rate = soundfile.read(SPEECH / "mary.wav", dtype="int16")
    with connect(url) as ws:
        ws.send((PROTO / "examples" / "start.json").read_text())
        ready = json.loads(ws.recv(timeout=60))
        validate_server_message(ready)
        ws.send(json.dumps({"type": "words", "words": [{"word": "bonjour", "start": 0.2, "end": 0.6}]}))
        for chunk in np.array_split(samples, len(samples) // (rate // 50)):
            ws.send(chunk.astype("<i2").tobytes())
        ws.send((PROTO / "examples" / "end.json").read_text())
        messages, code = received_until_close(ws)
    assert code == 1000
    for message in messages:
        validate_server_message(message)
    poses = [m for m in messages if m["type"] == "pose"]
    assert [p["frame"] for p in poses] == list(range(len(poses)))
    assert len(poses[0]["rotations"]) == len(ready["skeleton"]["joints"])
    assert messages[-1] == {"type": "end", "frames": len(poses), "audio_seconds": len(samples) / rate, "warnings": 0}


def test_errors_match_the_schema_and_the_documented_close_code(server):
    url, _ = server
    table = json.loads((PROTO / "examples" / "bad-inputs.json").read_text())
    documented = dict(re.findall(r"^\| `(\w+)` \| (\d+) \|", (PROTO / "PROTOCOL.md").read_text(), re.M))
    case = next(c for c in table["cases"] if c["case"] == "sample rate 0")
    with connect(url) as ws:
        ws.send(json.dumps(case["send"][0]["json"]))
        messages, code = received_until_close(ws)
    assert [m["type"] for m in messages] == ["error"]
    validate_server_message(messages[0])
    assert messages[0]["code"] == case["error"]
    assert code == case["close"] == int(documented[case["error"]])


def test_sigterm_stops_the_server_cleanly(server):
    _, process = server
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=30) == 0
