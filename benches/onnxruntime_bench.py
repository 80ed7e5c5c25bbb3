"""onnxruntime on one thread, beside `recell bench` (benches/run runs both).

(a) The naive graph a user would export: the frame encoder over all 61
    window frames, a standard bidirectional GRU over all of them, its centre
    output and the fusion; one session per call (batch 1). Checked first to
    compute the same latent as the bundle's step graph.
(b) The bundle's own graphs, one tick of B sessions each advancing a frame:
    frame_encoder (B rows), step (B rows), decoder (B rows).

Usage: python benches/onnxruntime_bench.py [--bundle models/default]
       [--batches 1,8,32,64,128] [--seconds 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "training"))
from recell_train.export import onnx_graph
from recell_train.models import FUTURE, HALF, PAST
from recell_train.reference import Trained

WINDOW = PAST + 1 + FUTURE


class NaiveStep(nn.Module):
    """ReCell's step as one would first write it: every window frame encoded,
    a full bidirectional GRU over the window, its output at the centre."""

    def __init__(self, trained: Trained) -> None:
        super().__init__()
        recell = trained.recell
        self.recell = recell
        hidden = recell.gru_forward.hidden_size
        self.gru = nn.GRU(hidden, hidden, batch_first=True, bidirectional=True)
        with torch.no_grad():
            for name in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"):
                getattr(self.gru, name).copy_(getattr(recell.gru_forward, name))
                getattr(self.gru, name + "_reverse").copy_(getattr(recell.gru_backward, name))

    def forward(self, window: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        output, _ = self.gru(self.recell.encoder(window))
        return self.recell.step(output[:, PAST], previous)


def session(path: Path) -> onnxruntime.InferenceSession:
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def timed(budget: float, call) -> np.ndarray:
    samples = []
    started = time.perf_counter()
    while len(samples) < 20 or time.perf_counter() - started < budget:
        t = time.perf_counter()
        call()
        samples.append(time.perf_counter() - t)
    return np.array(samples)


def row(label: str, batch: int, samples: np.ndarray, fps: float) -> str:
    mean, p99 = samples.mean(), np.quantile(samples, 0.99)
    per_frame = mean / batch
    timing = f"{mean * 1e3:.3f} / {p99 * 1e3:.3f}"
    return f"| {label} | {batch} | {timing} | {per_frame * 1e6:.1f} | {1 / fps / per_frame:.0f} |"


def naive_graph(trained: Trained, out: Path, width: int) -> Path:
    module = NaiveStep(trained).eval()
    path = out / "naive_step.onnx"
    examples = (torch.zeros(1, WINDOW, width), torch.zeros(1, trained.recell.latent))
    onnx.save(onnx_graph(module, examples, ["window", "previous"], ["latent"]), path)
    return path


def check_naive(naive, ours: dict, width: int, latent: int) -> float:
    rng = np.random.default_rng(0)
    window = rng.normal(size=(1, WINDOW, width)).astype(np.float32)
    previous = rng.normal(size=(1, latent)).astype(np.float32)
    encoded = ours["frame_encoder"].run(None, {"frame": window[0]})[0]
    gates = encoded.shape[1] // 2  # [forward | backward] input projections
    inputs = {
        "past": encoded[None, :HALF, :gates],
        "future_reversed": encoded[PAST:, gates:][::-1][None].copy(),
        "previous": previous,
    }
    expected = ours["step"].run(None, inputs)[0]
    got = naive.run(None, {"window": window, "previous": previous})[0]
    return float(np.abs(got - expected).max())


def engine_tick(ours: dict, encoder_inputs: dict, step_inputs: dict):
    """One tick of the bundle's graphs: encode, step, decode."""

    def tick() -> None:
        ours["frame_encoder"].run(None, encoder_inputs)
        latents = ours["step"].run(None, step_inputs)[0]
        ours["decoder"].run(None, {"latent": latents})

    return tick


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--batches", default="1,8,32,64,128")
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    torch.set_num_threads(1)
    trained = Trained.load(args.bundle / "weights.pt")
    width = trained.weights["feature_width"]
    latent = trained.recell.latent
    step_inputs = {
        t["name"]: t["shape"][1:]
        for t in json.loads((args.bundle / "bundle.json").read_text())["graphs"]["step"]["inputs"]
    }
    fps = 30.0
    ours = {name: session(args.bundle / f"{name}.onnx") for name in ("frame_encoder", "step", "decoder")}
    rng = np.random.default_rng(1)
    print(f"onnxruntime {onnxruntime.__version__}, one thread")
    print("| graph | batch | call mean / p99 (ms) | µs per session-frame | sessions/core |")
    print("|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as scratch:
        naive = session(naive_graph(trained, Path(scratch), width))
        difference = check_naive(naive, ours, width, latent)
        window = rng.normal(size=(1, WINDOW, width)).astype(np.float32)
        previous = rng.normal(size=(1, latent)).astype(np.float32)
        samples = timed(
            args.seconds,
            lambda: naive.run(None, {"window": window, "previous": previous}),
        )
        print(row("(a) naive: bidirectional GRU over 61 frames", 1, samples, fps))
    for batch in batches:
        frame = rng.normal(size=(batch, width)).astype(np.float32)
        past = rng.normal(size=(batch, *step_inputs["past"])).astype(np.float32)
        future = rng.normal(size=(batch, *step_inputs["future_reversed"])).astype(np.float32)
        prev = rng.normal(size=(batch, latent)).astype(np.float32)

        tick = engine_tick(
            ours,
            {"frame": frame},
            {"past": past, "future_reversed": future, "previous": prev},
        )
        print(
            row(
                "(b) ours: encoder + step + decoder",
                batch,
                timed(args.seconds, tick),
                fps,
            )
        )
    print(f"\nnaive graph vs the bundle's step graph on the same window: largest difference {difference:.2e}")


if __name__ == "__main__":
    main()
