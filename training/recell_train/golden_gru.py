"""Write a tiny ONNX graph with a native GRU node, for the Rust test that
tract's GRU keeps no state between calls once recell has planned it
(tests/data/graphs/gru.onnx: x (batch, 5, 4) -> h (batch, 8), the last
hidden state from zero; random weights, seed 0).

Run from the project root:

    PYTHONPATH=training training/.venv/bin/python -m recell_train.golden_gru --out tests/data/graphs
"""

import argparse
from pathlib import Path

import torch
from torch import nn


class LastState(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.gru = nn.GRU(4, 8, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, state = self.gru(x)
        return state[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.manual_seed(0)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        LastState().eval(),
        (torch.zeros(2, 5, 4),),
        str(args.out / "gru.onnx"),
        input_names=["x"],
        output_names=["h"],
        dynamic_axes={"x": {0: "batch"}, "h": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )


if __name__ == "__main__":
    main()
