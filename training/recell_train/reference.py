"""The trained models loaded from weights.pt, and reference generation: the
PyTorch model run frame by frame from a zero start over a whole recording,
decoded, overlap-averaged, smoothed and de-normalised. This is the oracle that
the exported graphs and the Rust server must reproduce.

Pipeline for features of N frames (N >= 3):
1. zero frames pad 30 frames before and after; every frame is encoded once;
2. for t = 0 .. N-3: the window of frames t-30 .. t+30 and the previous latent
   (zero for t = 0) give latent t;
3. latent t decodes to the poses of frames t, t+1, t+2; each pose is the mean
   of the decodings that cover it (three inside, fewer at the ends);
4. Savitzky-Golay (window 9, order 3) along time on every channel, the ends
   extended with their edge values (scipy's mode "nearest");
5. [0, 1] back to pose features, constant channels re-inserted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.signal import savgol_coeffs

from recell_train.data import DataError, PoseCodec
from recell_train.models import ReCell, WindowedAutoEncoder, overlap_average
from recell_train.settings import recell_settings
from recell_train.train import WEIGHTS_FORMAT


@dataclass
class Trained:
    ae: WindowedAutoEncoder
    recell: ReCell
    codec: PoseCodec
    weights: dict

    @classmethod
    def load(cls, path: Path) -> Trained:
        try:
            weights = torch.load(path, weights_only=False)
        except Exception as error:  # torch raises many kinds for a damaged file
            raise DataError(f"{path}: cannot read these weights ({error})") from error
        if not isinstance(weights, dict) or weights.get("format") != WEIGHTS_FORMAT:
            raise DataError(f"{path}: not a {WEIGHTS_FORMAT} file (was the run trained to the end?)")
        return cls.from_weights(weights)

    @classmethod
    def from_weights(cls, weights: dict) -> Trained:
        """From the contents of a weights.pt (for instance a run's, with another epoch's ReCell)."""
        codec = PoseCodec.from_json(weights["codec"])
        latent = weights["config"]["latent"]
        ae = WindowedAutoEncoder(codec.width, latent)
        ae.load_state_dict(weights["ae"])
        mean = np.array(weights["mfcc_mean"], np.float32)
        config = weights["config"]
        std = np.array(weights["mfcc_std"], np.float32)
        recell = ReCell(weights["feature_width"], mean, std, latent, **recell_settings(config))
        recell.load_state_dict(weights["recell"])
        ae.eval()
        recell.eval()
        return cls(ae, recell, codec, weights)

    def output(self, latents: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Steps 3-5 of the pipeline above for (N - 2, latent) latents: the (N, kept) overlap-averaged unit poses before
        smoothing, and the (N, pose features) final poses."""
        with torch.no_grad():
            unit = overlap_average(self.ae.decode(latents).numpy())
        return unit, self.codec.decode(self.smoothing.apply(unit))

    @property
    def smoothing(self) -> Smoothing:
        """The run's smoothing (runs from before it was a setting used the centred (9, 3) filter)."""
        config = self.weights["config"]
        window = config.get("smoothing_window", 9)
        order = config.get("smoothing_order", 3)
        return Smoothing(window, order, config.get("smoothing_lookahead", window // 2))


@dataclass
class Generation:
    features: np.ndarray  # (N, feature width): the model's input
    latents: np.ndarray  # (N - 2, latent)
    unit_poses: np.ndarray  # (N, kept) overlap-averaged, before smoothing
    poses: np.ndarray  # (N, pose features) final


@dataclass(frozen=True)
class Smoothing:
    """A Savitzky-Golay filter along time: each frame the polynomial of `order` fitted to the
    `window` frames from window - 1 - lookahead before it to `lookahead` after it, evaluated at it
    (lookahead window // 2: centred, scipy's savgol_filter; 0: causal); the ends extended with their
    edge frames (mode="nearest")."""

    window: int = 9
    order: int = 3
    lookahead: int = 4

    def apply(self, unit: np.ndarray) -> np.ndarray:
        behind = self.window - 1 - self.lookahead
        weights = savgol_coeffs(self.window, self.order, pos=behind, use="dot")
        padded = np.pad(unit.astype(np.float64), ((behind, self.lookahead), (0, 0)), mode="edge")
        smoothed = sum(weight * padded[j : j + len(unit)] for j, weight in enumerate(weights))
        return smoothed.astype(np.float32)


@torch.no_grad()
def generate(trained: Trained, features: np.ndarray) -> Generation:
    if len(features) < 3:
        raise DataError(f"need at least 3 frames of features, got {len(features)}")
    recell = trained.recell
    padded = torch.from_numpy(np.pad(features, ((recell.past, recell.future), (0, 0))).astype(np.float32))
    encoded = recell.encoder(padded)
    previous = torch.zeros(1, recell.latent)
    latents = []
    for t in range(len(features) - 2):
        centre = recell.window_centre(encoded[None, t : t + recell.window])
        previous = trained.recell.step(centre, previous)
        latents.append(previous[0])
    latents = torch.stack(latents)
    unit, poses = trained.output(latents)
    return Generation(features, latents.numpy(), unit, poses)
