"""The two networks: the windowed auto-encoder (paper §3.3), with the
averaging of its overlapping three-frame decodings into poses, and ReCell
(paper §3.2, §3.4, as ../shared/reference/reference-notes.md reads them).

ReCell's encoder is a bidirectional GRU over a window of `past` frames, the
centre and `future` frames (30, 1, 30 in the paper), whose output at the
window centre is all that is used. That output depends only on the forward
direction over the past + 1 frames up to the centre and the backward
direction over the future + 1 frames from the end back to it, so the module
holds the two directions as two GRUs and runs exactly those steps: the same
function as the full bidirectional GRU, at half the work, and the form the
server's step graph takes. Fewer future frames, less latency (issue 18).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

PAST = 30  # the paper's window frames before the centre
FUTURE = 30  # and after it


class WindowedAutoEncoder(nn.Module):
    """Three consecutive poses in [0, 1] <-> a latent in (-1, 1)."""

    def __init__(self, pose_width: int, latent: int = 60, hidden: int = 512) -> None:
        super().__init__()
        self.pose_width = pose_width
        self.encoder = nn.Sequential(nn.Linear(3 * pose_width, hidden), nn.ReLU(), nn.Linear(hidden, latent), nn.Tanh())
        self.decoder_layers = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(), nn.Linear(hidden, 3 * pose_width))

    def encode(self, poses: torch.Tensor) -> torch.Tensor:
        """(..., 3, pose_width) -> (..., latent)"""
        return self.encoder(poses.flatten(-2))

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(..., latent) -> (..., 3, pose_width) in [0, 1]"""
        out = (torch.tanh(self.decoder_layers(latent)) + 1) / 2
        return out.unflatten(-1, (3, self.pose_width))

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(poses))


def overlap_average(decoded: np.ndarray) -> np.ndarray:
    """(N - 2, 3, width) decodings -> (N, width): the mean of those covering each frame."""
    frames = len(decoded) + 2
    total = np.zeros((frames, decoded.shape[2]), np.float64)
    count = np.zeros((frames, 1))
    for offset in range(3):
        total[offset : offset + len(decoded)] += decoded[:, offset]
        count[offset : offset + len(decoded)] += 1
    return (total / count).astype(np.float32)


class FrameEncoder(nn.Module):
    """One speech feature frame -> its highway encoding. The MFCC columns are
    standardised with the training set's statistics first (fixed, not learnt).

    A timbre-blind encoder reads of the MFCC only c0, the level: the columns
    of c1 on are zeroed after standardisation, in training and in the
    exported graph alike, so the model can key its motion only to what a
    synthetic corpus's loudness-driven gestures share with any real voice
    (the loudness and the transcript), not to its TTS voices' colour."""

    def __init__(
        self,
        width: int,
        mfcc_mean: torch.Tensor,
        mfcc_std: torch.Tensor,
        hidden: int = 150,
        timbre_blind: bool = False,
    ) -> None:
        super().__init__()
        shift = torch.zeros(width)
        scale = torch.ones(width)
        shift[: len(mfcc_mean)] = mfcc_mean
        scale[: len(mfcc_std)] = mfcc_std
        self.register_buffer("shift", shift)
        self.register_buffer("scale", scale)
        reads = None
        if timbre_blind:
            reads = torch.ones(width)
            reads[1 : len(mfcc_mean)] = 0.0
        self.register_buffer("reads", reads)  # None: every column read, and nothing in the weights
        blocks = []
        for index in range(3):
            blocks += [
                nn.Linear(width if index == 0 else hidden, hidden),
                nn.BatchNorm1d(hidden),
                nn.ReLU(),
                nn.Dropout(0.1),
            ]
        self.blocks = nn.Sequential(*blocks)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(..., width) -> (..., hidden), every frame on its own."""
        shape = frames.shape[:-1]
        x = (frames.reshape(-1, frames.shape[-1]) - self.shift) / self.scale
        if self.reads is not None:
            x = x * self.reads
        return self.blocks(x).reshape(*shape, -1)


class ReCell(nn.Module):
    def __init__(
        self,
        feature_width: int,
        mfcc_mean,
        mfcc_std,
        latent: int = 60,
        hidden: int = 150,
        past: int = PAST,
        future: int = FUTURE,
        timbre_blind: bool = False,
    ) -> None:
        super().__init__()
        if past < 0 or future < 0:
            raise ValueError(f"a window of {past} past and {future} future frames: both must be 0 or more")
        self.latent = latent
        self.past, self.future = past, future
        self.encoder = FrameEncoder(
            feature_width, torch.as_tensor(mfcc_mean), torch.as_tensor(mfcc_std), hidden, timbre_blind
        )
        self.gru_forward = nn.GRU(hidden, hidden, batch_first=True)
        self.gru_backward = nn.GRU(hidden, hidden, batch_first=True)
        self.previous_highway = nn.Sequential(nn.Linear(latent, 40), nn.ReLU(), nn.Linear(40, hidden), nn.Dropout(0.5))
        self.fuse = nn.Sequential(nn.BatchNorm1d(3 * hidden), nn.ReLU(), nn.Dropout(0.1), nn.Linear(3 * hidden, latent))

    def centre(self, past: torch.Tensor, future_reversed: torch.Tensor) -> torch.Tensor:
        """The bidirectional GRU's output at the centre of a window.

        past: (batch, past + 1, hidden) encodings of frames t - past .. t;
        future_reversed: (batch, future + 1, hidden) encodings of frames t + future down to t.
        """
        _, forward_state = self.gru_forward(past)
        _, backward_state = self.gru_backward(future_reversed)
        return torch.cat([forward_state[-1], backward_state[-1]], dim=-1)

    def step(self, centre: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """Next latent from the window's centre output and the previous latent."""
        return self.fuse(torch.cat([centre, self.previous_highway(previous)], dim=-1))

    @property
    def window(self) -> int:
        """Frames in one window: past, the centre, future."""
        return self.past + 1 + self.future

    def window_centre(self, windows: torch.Tensor) -> torch.Tensor:
        """The centre output of whole windows, (batch, window, hidden)."""
        return self.centre(windows[:, : self.past + 1], windows[:, self.past :].flip(1))

    def centres(self, encoded: torch.Tensor, steps: int) -> torch.Tensor:
        """Centre outputs of `steps` consecutive windows over (batch, steps + window - 1, hidden)."""
        windows = encoded.unfold(1, self.window, 1)  # (batch, steps, hidden, window)
        windows = windows.permute(0, 1, 3, 2).reshape(-1, self.window, encoded.shape[-1])
        return self.window_centre(windows).reshape(encoded.shape[0], steps, -1)
