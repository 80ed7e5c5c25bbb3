"""Training data as `recell dataset` writes it, and the pose codec.

The Rust binary turns a GENEA-layout folder into per-clip speech and pose
feature arrays plus a manifest; this module loads them and fits what training
learns from the data itself: which pose channels are constant over the whole
training split (dropped, and re-inserted when writing BVH), the min-max range
of the kept channels (the auto-encoder works in [0, 1]) and the mean and
spread of the MFCC columns (standardised inside the model).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recell_train import recell

CONSTANT_TOLERANCE = 1e-6  # a channel whose range over trn/ is below this is constant


class DataError(ValueError):
    pass


@dataclass
class ClipArrays:
    split: str
    name: str
    speech: np.ndarray  # (frames, mfcc + text) float32
    pose: np.ndarray  # (frames, pose features) float32


@dataclass
class Corpus:
    root: Path
    manifest: dict
    clips: list[ClipArrays]

    @property
    def mfcc_columns(self) -> int:
        return self.manifest["speech_columns"]["mfcc"]

    @property
    def text_columns(self) -> int:
        return self.manifest["speech_columns"]["text"]

    def split(self, name: str) -> list[ClipArrays]:
        return [c for c in self.clips if c.split == name]


def prepare(data: Path, work: Path, normalise_level: bool = False) -> Path:
    """The arrays folder for `data`: `data` itself if it holds a manifest, else
    `recell dataset` is run on it (a GENEA-layout folder) into `work`, with
    `--normalise-level` if asked."""
    if (data / "manifest.json").is_file():
        return data
    if not (data / "trn").is_dir():
        raise DataError(f"{data}: neither a `recell dataset` output (manifest.json) nor a GENEA folder (trn/)")
    if not (work / "manifest.json").is_file():
        print(f"converting {data} with recell dataset into {work}", flush=True)
        recell.run("dataset", data, "-o", work, *(["--normalise-level"] if normalise_level else []))
    return work


def load(arrays: Path) -> Corpus:
    manifest_path = arrays / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DataError(f"{manifest_path}: {error}") from error
    if manifest.get("format") != "recell.dataset.v1":
        raise DataError(f"{manifest_path}: format is {manifest.get('format')!r}, expected 'recell.dataset.v1'")
    clips = []
    speech_width = manifest["speech_columns"]["mfcc"] + manifest["speech_columns"]["text"]
    pose_width = len(manifest["pose_channels"])
    for entry in manifest["clips"]:
        speech, pose = _array(arrays / entry["speech"]), _array(arrays / entry["pose"])
        if speech.shape != (entry["frames"], speech_width) or pose.shape != (entry["frames"], pose_width):
            raise DataError(
                f"{arrays / entry['speech']}: shapes {speech.shape} and {pose.shape} do not match the manifest "
                f"({entry['frames']} frames, {speech_width} speech and {pose_width} pose columns)"
            )
        clips.append(ClipArrays(entry["split"], entry["name"], speech, pose))
    if not any(c.split == "trn" for c in clips):
        raise DataError(f"{manifest_path}: no trn clips")
    return Corpus(arrays, manifest, clips)


def _array(path: Path) -> np.ndarray:
    try:
        return np.load(path).astype(np.float32)
    except (OSError, ValueError) as error:
        raise DataError(f"{path}: {error}") from error


@dataclass
class PoseCodec:
    """Full pose features <-> the auto-encoder's [0, 1] space of kept channels."""

    kept: np.ndarray  # indices of the kept channels
    constants: np.ndarray  # values of all channels (those of dropped channels are used)
    minimum: np.ndarray  # per kept channel
    maximum: np.ndarray

    @classmethod
    def fit(cls, poses: list[np.ndarray]) -> PoseCodec:
        stacked = np.concatenate(poses).astype(np.float64)
        low, high = stacked.min(axis=0), stacked.max(axis=0)
        kept = np.flatnonzero(high - low > CONSTANT_TOLERANCE)
        if len(kept) == 0:
            raise DataError("every pose channel is constant over the training clips: nothing to learn")
        return cls(kept, stacked[0].copy(), low[kept], high[kept])

    @property
    def width(self) -> int:
        return len(self.kept)

    def encode(self, pose: np.ndarray) -> np.ndarray:
        return ((pose[..., self.kept] - self.minimum) / (self.maximum - self.minimum)).astype(np.float32)

    def decode(self, unit: np.ndarray) -> np.ndarray:
        full = np.broadcast_to(self.constants, (*unit.shape[:-1], len(self.constants))).copy()
        full[..., self.kept] = unit * (self.maximum - self.minimum) + self.minimum
        return full.astype(np.float32)

    def to_json(self) -> dict:
        return {
            "kept_channels": self.kept.tolist(),
            "constant_values": self.constants.tolist(),
            "minimum": self.minimum.tolist(),
            "maximum": self.maximum.tolist(),
        }

    @classmethod
    def from_json(cls, data: dict) -> PoseCodec:
        return cls(
            np.array(data["kept_channels"], dtype=np.int64),
            np.array(data["constant_values"]),
            np.array(data["minimum"]),
            np.array(data["maximum"]),
        )


def mfcc_statistics(speech: list[np.ndarray], columns: int) -> tuple[np.ndarray, np.ndarray]:
    stacked = np.concatenate([s[:, :columns] for s in speech]).astype(np.float64)
    return stacked.mean(axis=0), np.maximum(stacked.std(axis=0), 1e-3)
