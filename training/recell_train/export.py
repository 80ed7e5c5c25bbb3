"""python -m recell_train.export RUN_DIR -o models/NAME [--epoch N]: the model bundle.

Writes three ONNX graphs with a dynamic batch axis (each an exact rewrite of
the trained PyTorch modules, checked against them with onnxruntime), the
bundle.json that holds everything the server needs to reproduce training's
processing (schema: training/bundle.schema.json), vocab.json for
`recell features`, and weights.pt for the reference inference.

- frame_encoder.onnx: frame (batch, width) -> encoding (batch, 900): the
  frame's highway encoding already multiplied by both GRUs' input weights
  (forward gates r z n, then backward gates r z n, input biases added), so
  that each frame's input projection is computed once, not 31 times;
- step.onnx: past (batch, 31, 450) = the forward projections (the first
  half of the encodings) of frames t-30 .. t, future_reversed (batch, 31,
  450) = the backward projections (the second half) of frames t+30 down to t,
  previous (batch, latent) -> latent (batch, latent). The recurrences are
  written out step by step (one matrix product with the recurrent weights and
  the gate arithmetic per step), which batches well in tract, whose fused GRU
  op runs one row at a time;
- decoder.onnx: latent (batch, latent) -> poses (batch, 3, kept) in [0, 1]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch
from torch import nn
from torch.nn import functional

from recell_train.data import DataError
from recell_train.models import ReCell, overlap_average
from recell_train.recell import RecellError
from recell_train.reference import Trained
from recell_train.train import epoch_weights_path, saved_epochs

BUNDLE_FORMAT_VERSION = 1
OPSET = 18  # the oldest opset the torch.export-based exporter writes
RECURRENT_OPS = {"GRU", "LSTM", "RNN", "Loop", "Scan"}
PARITY_TOLERANCE = 1e-5  # any graph against its PyTorch module, given the same inputs
FREE_RUNNING_TOLERANCE = 1e-3  # the whole auto-regressive loop, each side on its own outputs


def input_projections(recell: ReCell, encoded: torch.Tensor) -> torch.Tensor:
    """(..., hidden) encodings -> (..., 6 hidden): both GRUs' input-side gate pre-activations."""
    forward = functional.linear(encoded, recell.gru_forward.weight_ih_l0, recell.gru_forward.bias_ih_l0)
    backward = functional.linear(encoded, recell.gru_backward.weight_ih_l0, recell.gru_backward.bias_ih_l0)
    return torch.cat([forward, backward], dim=-1)


def tanh_from_exp(x: torch.Tensor) -> torch.Tensor:
    """tanh written as 1 - 2 / (exp(2x) + 1), the same function, for tract.

    tract's float32 Tanh is a rational fit clamped to [-7.5, 7.5], so beyond that it returns
    tanh(7.5), up to 6e-7 off. About 3 % of the default model's GRU candidate pre-activations
    lie beyond 7.5, and the auto-regression amplified that to 1e-3 in the poses of a whole clip;
    tract's Exp has no such clamp (measured: 6e-5, within the 1e-4 the server promises).
    """
    return 1 - 2 / (torch.exp(2 * x) + 1)


def unrolled_gru(gru: nn.GRU, projected: torch.Tensor) -> torch.Tensor:
    """The last hidden state of `gru` from zero over (batch, steps, 3 hidden) input projections,
    one explicit step at a time (PyTorch's gate order r, z, n)."""
    hidden = gru.hidden_size
    state = projected.new_zeros(projected.shape[0], hidden)
    for step in range(projected.shape[1]):
        gx = projected[:, step]
        gh = functional.linear(state, gru.weight_hh_l0, gru.bias_hh_l0)
        reset_update = torch.sigmoid(gx[:, : 2 * hidden] + gh[:, : 2 * hidden])
        reset, update = reset_update[:, :hidden], reset_update[:, hidden:]
        candidate = tanh_from_exp(gx[:, 2 * hidden :] + reset * gh[:, 2 * hidden :])
        state = candidate + update * (state - candidate)
    return state


class _FrameEncoder(nn.Module):
    def __init__(self, trained: Trained) -> None:
        super().__init__()
        self.recell = trained.recell

    def forward(self, frame):
        return input_projections(self.recell, self.recell.encoder(frame))


class _Step(nn.Module):
    def __init__(self, trained: Trained) -> None:
        super().__init__()
        self.recell = trained.recell

    def forward(self, past, future_reversed, previous):
        recell = self.recell
        forward = unrolled_gru(recell.gru_forward, past)
        backward = unrolled_gru(recell.gru_backward, future_reversed)
        return recell.step(torch.cat([forward, backward], dim=-1), previous)


class _Decoder(nn.Module):
    def __init__(self, trained: Trained) -> None:
        super().__init__()
        self.ae = trained.ae

    def forward(self, latent):
        return self.ae.decode(latent)


def _graph_spec(file: str, inputs: list[tuple[str, list]], outputs: list[tuple[str, list]]) -> dict:
    return {
        "file": file,
        "inputs": [{"name": n, "shape": s} for n, s in inputs],
        "outputs": [{"name": n, "shape": s} for n, s in outputs],
    }


def onnx_graph(module: nn.Module, examples: tuple, names_in: list[str], names_out: list[str]) -> onnx.ModelProto:
    """`module` as one self-contained ONNX graph with a dynamic first (batch) axis on every input,
    from PyTorch's supported torch.export-based exporter, made loadable by tract 0.23."""
    batch = torch.export.Dim("batch")
    with warnings.catch_warnings(), _quiet_logger("torch.onnx._internal.exporter._registration"):
        # None is about these graphs: every input shares the one batch axis, as intended (the
        # exporter says its name "will not be used" from the second input on); PyTorch's own
        # tracing of nn.GRU calls a function PyTorch deprecates; torchvision's ops, which no
        # graph here uses, are not registered.
        warnings.filterwarnings("ignore", message=r".*axis name: batch will not be used", category=UserWarning)
        warnings.filterwarnings("ignore", message=r"_check_is_size will be removed", category=FutureWarning)
        warnings.filterwarnings("ignore", message=r"The tensor attributes .*_flat_weights", category=UserWarning)
        program = torch.onnx.export(
            module,
            examples,
            input_names=names_in,
            output_names=names_out,
            dynamic_shapes=tuple({0: batch} for _ in examples),
            opset_version=OPSET,
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    graph = program.model_proto
    _spell_out_for_tract(graph)
    return graph


@contextlib.contextmanager
def _quiet_logger(name: str):
    """Only errors from the logger `name` while the block runs."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _spell_out_for_tract(graph: onnx.ModelProto) -> None:
    """Two things the exporter leaves implicit that tract 0.23 reads differently (both seen as
    load errors in tract): a ConstantOfShape without a `value` is float32 zero by the ONNX spec,
    which tract takes for float64; and the shapes recorded for intermediate values name the
    batch symbol in a way tract cannot unify with a concrete batch size, so they are dropped
    (tract infers every intermediate shape itself)."""
    for node in graph.graph.node:
        if node.op_type == "ConstantOfShape" and not node.attribute:
            zero = onnx.numpy_helper.from_array(np.zeros(1, np.float32))
            node.attribute.append(onnx.helper.make_attribute("value", zero))
    del graph.graph.value_info[:]


def export_graphs(trained: Trained, out: Path) -> dict:
    width = trained.weights["feature_width"]
    gates = 3 * trained.recell.gru_forward.hidden_size  # one GRU's input projection
    latent = trained.recell.latent
    kept = trained.codec.width
    specs = {
        "frame_encoder": _graph_spec(
            "frame_encoder.onnx", [("frame", ["batch", width])], [("encoding", ["batch", 2 * gates])]
        ),
        "step": _graph_spec(
            "step.onnx",
            [
                ("past", ["batch", trained.recell.past + 1, gates]),
                ("future_reversed", ["batch", trained.recell.future + 1, gates]),
                ("previous", ["batch", latent]),
            ],
            [("latent", ["batch", latent])],
        ),
        "decoder": _graph_spec("decoder.onnx", [("latent", ["batch", latent])], [("poses", ["batch", 3, kept])]),
    }
    modules = {"frame_encoder": _FrameEncoder(trained), "step": _Step(trained), "decoder": _Decoder(trained)}
    for name, spec in specs.items():
        examples = tuple(torch.zeros(2, *s["shape"][1:]) for s in spec["inputs"])
        names_in = [s["name"] for s in spec["inputs"]]
        names_out = [s["name"] for s in spec["outputs"]]
        onnx.save(onnx_graph(modules[name].eval(), examples, names_in, names_out), out / spec["file"])
    recurrent = [n.op_type for n in onnx.load(str(out / "step.onnx")).graph.node if n.op_type in RECURRENT_OPS]
    if recurrent:
        raise DataError(f"step.onnx holds recurrent ops {recurrent}; the recurrence should be written out")
    return specs


def bundle_json(trained: Trained, name: str, graphs: dict) -> dict:
    weights = trained.weights
    dataset = weights["dataset"]
    mfcc, text = dataset["speech_columns"]["mfcc"], dataset["speech_columns"]["text"]
    return {
        "format": "recell.bundle",
        "format_version": BUNDLE_FORMAT_VERSION,
        "name": name,
        "fps": dataset["fps"],
        "audio": dataset["mfcc"],
        "text": {"vocabulary": dataset["vocabulary"]["symbols"], "file": "vocab.json", "lowercase": True},
        "input": {
            "width": weights["feature_width"],
            "mfcc_columns": [0, mfcc],
            "text_columns": [mfcc, mfcc + text],
            "transcript_flag_column": mfcc + text,
            "padding": "frames before the start and after the end of a recording are all zeros",
        },
        "window": {"past": trained.recell.past, "future": trained.recell.future},
        "latent_size": trained.recell.latent,
        "decoding": {"poses_per_latent": 3, "latent_t_covers_frames": [0, 1, 2], "overlap": "mean"},
        "smoothing": {
            "method": "savitzky_golay",
            "window": trained.smoothing.window,
            "order": trained.smoothing.order,
            "lookahead": trained.smoothing.lookahead,
            "edges": "nearest",
        },
        "skeleton": dataset["skeleton"],
        "pose": {"channels": dataset["pose_channels"], **trained.codec.to_json()},
        "graphs": graphs,
        "provenance": {**weights["provenance"], "config": weights["config"]},
        "metrics": {},
    }


def parity(trained: Trained, bundle: Path, features: np.ndarray) -> dict[str, float]:
    """How far onnxruntime on the bundle's graphs is from PyTorch over a whole clip run frame by frame.

    "same_inputs": the largest difference of any graph's output when each graph gets exactly the
    inputs PyTorch's own run gave that module (the frames, PyTorch's window encodings and previous
    latent, PyTorch's latents): whether the graphs compute the same functions.
    "free_running": the largest difference of latents and decoded poses when onnxruntime runs the
    whole loop on its own outputs, where float32 rounding differences feed back through the
    auto-regression.
    """
    from recell_train.reference import generate

    reference = generate(trained, features)
    sessions = {
        n: onnxruntime.InferenceSession(str(bundle / f"{n}.onnx")) for n in ("frame_encoder", "step", "decoder")
    }
    past, future = trained.recell.past, trained.recell.future
    padded = np.pad(features, ((past, future), (0, 0))).astype(np.float32)
    with torch.no_grad():
        torch_encoded = input_projections(trained.recell, trained.recell.encoder(torch.from_numpy(padded))).numpy()
    encoded = sessions["frame_encoder"].run(None, {"frame": padded})[0]
    worst_same = float(np.abs(encoded - torch_encoded).max())

    gates = encoded.shape[1] // 2

    def step(windows: np.ndarray, previous: np.ndarray) -> np.ndarray:
        inputs = {
            "past": windows[None, : past + 1, :gates],
            "future_reversed": windows[past:, gates:][::-1][None].copy(),
        }
        return sessions["step"].run(None, {**inputs, "previous": previous[None]})[0][0]

    previous = np.zeros(trained.recell.latent, np.float32)
    free = []
    for t in range(len(features) - 2):
        window = slice(t, t + trained.recell.window)
        torch_previous = reference.latents[t - 1] if t > 0 else np.zeros_like(previous)
        same = step(torch_encoded[window], torch_previous)
        worst_same = max(worst_same, float(np.abs(same - reference.latents[t]).max()))
        previous = step(encoded[window], previous)
        free.append(previous)
    decoded = sessions["decoder"].run(None, {"latent": reference.latents})[0]
    with torch.no_grad():
        torch_decoded = trained.ae.decode(torch.from_numpy(reference.latents)).numpy()
    worst_same = max(worst_same, float(np.abs(decoded - torch_decoded).max()))
    free = np.stack(free)
    unit = overlap_average(sessions["decoder"].run(None, {"latent": free})[0])
    worst_free = max(np.abs(free - reference.latents).max(), np.abs(unit - reference.unit_poses).max())
    return {"same_inputs": worst_same, "free_running": float(worst_free)}


def check_parity(trained: Trained, bundle: Path, features: np.ndarray) -> dict[str, float]:
    result = parity(trained, bundle, features)
    if result["same_inputs"] > PARITY_TOLERANCE or result["free_running"] > FREE_RUNNING_TOLERANCE:
        raise DataError(
            f"onnxruntime and PyTorch differ by {result['same_inputs']:.2e} on the same inputs (limit "
            f"{PARITY_TOLERANCE:.0e}) and by {result['free_running']:.2e} running freely "
            f"(limit {FREE_RUNNING_TOLERANCE:.0e})"
        )
    return result


def export(run: Path, out: Path, parity_features: np.ndarray | None = None, epoch: int | None = None) -> Path:
    """The bundle of a finished run: its kept ReCell epoch, or `epoch` (one of RUN/epochs)."""
    weights_path = run / "weights.pt"
    if not weights_path.is_file():
        state = "nothing"
        if (run / "checkpoint.pt").is_file():
            checkpoint = torch.load(run / "checkpoint.pt", weights_only=False)
            state = f"a checkpoint at {checkpoint['stage']} epoch {checkpoint['epoch']}"
        raise DataError(f"{run} has no weights.pt (it holds {state}): train the run to the end first")
    out.mkdir(parents=True, exist_ok=True)
    if epoch is None:
        shutil.copyfile(weights_path, out / "weights.pt")
    else:
        torch.save(with_epoch(torch.load(weights_path, weights_only=False), run, epoch), out / "weights.pt")
    trained = Trained.load(out / "weights.pt")
    graphs = export_graphs(trained, out)
    bundle = bundle_json(trained, out.name, graphs)
    (out / "bundle.json").write_text(json.dumps(bundle, indent=1) + "\n")
    vocabulary = {"format": "recell.vocab.v1", "symbols": bundle["text"]["vocabulary"]}
    (out / "vocab.json").write_text(json.dumps(vocabulary, indent=2) + "\n")
    if parity_features is not None:
        result = check_parity(trained, out, parity_features)
        print(
            f"onnxruntime equals PyTorch within {result['same_inputs']:.2e} on the same inputs and "
            f"{result['free_running']:.2e} running freely, over {len(parity_features)} frames",
            file=sys.stderr,
        )
    return out


def with_epoch(weights: dict, run: Path, epoch: int) -> dict:
    """A run's weights with the ReCell weights of `epoch` in place of the kept epoch's."""
    path = epoch_weights_path(run, epoch)
    if not path.is_file():
        saved = ", ".join(f"{saved:02d}" for saved in saved_epochs(run)) or "none"
        raise DataError(f"--epoch {epoch}: {run} saved no such epoch (it saved {saved})")
    provenance = {**weights["provenance"], "selected_epoch": {"epoch": epoch, "chosen_after_the_run": True}}
    return {**weights, "recell": torch.load(path), "provenance": provenance}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path, help="a training run folder (python -m recell_train.train)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="bundle folder, e.g. models/NAME")
    parser.add_argument(
        "--epoch", type=int, help="bundle this ReCell epoch's weights (RUN/epochs) instead of the one the run kept"
    )
    args = parser.parse_args(argv)
    try:
        export(args.run, args.output, parity_features=_first_val_clip_features(args.run), epoch=args.epoch)
    except (DataError, RecellError) as error:
        sys.exit(f"error: {error}")
    print(f"bundle in {args.output}", file=sys.stderr)


def _first_val_clip_features(run: Path) -> np.ndarray | None:
    """Speech features of one held-out clip, for the parity check."""
    from recell_train import data as data_module
    from recell_train.train import add_transcript_flag

    manifest_path = run / "arrays" / "manifest.json"
    if not manifest_path.is_file():
        return None
    corpus = data_module.load(manifest_path.parent)
    clips = corpus.split("val") or corpus.split("trn")
    return add_transcript_flag(clips[0].speech)


if __name__ == "__main__":
    main()
