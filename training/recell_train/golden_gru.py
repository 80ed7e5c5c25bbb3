"""Write a tiny ONNX graph with a native GRU node, for the Rust test that
tract's GRU keeps no state between calls once recell has planned it
(tests/data/graphs/gru.onnx: x (batch, 5, 4) -> h (batch, 8), the last
hidden state from zero; random weights, seed 0).

Run from the project root:

    PYTHONPATH=training training/.venv/bin/python -m recell_train.golden_gru --out tests/data/graphs
"""

import argparse
from pathlib import Path

import onnx
import torch
from torch import nn

from recell_train.export import onnx_graph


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
    graph = onnx_graph(LastState().eval(), (torch.zeros(2, 5, 4),), ["x"], ["h"])
    onnx.save(graph, args.out / "gru.onnx")


if __name__ == "__main__":
    main()
