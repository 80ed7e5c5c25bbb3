"""The `recell` binary, which owns every data format: training calls it to
turn GENEA folders into arrays, to write BVH files and to compute joint
positions, so that Python never parses or writes those formats itself."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

PROJECT_ROOT = Path(__file__).resolve().parents[2]


class RecellError(RuntimeError):
    pass


def binary() -> Path:
    """$RECELL_BIN, else the newer of the project's release and debug builds, else `recell` on PATH."""
    if os.environ.get("RECELL_BIN"):
        return Path(os.environ["RECELL_BIN"])
    builds = [PROJECT_ROOT / "target" / kind / "recell" for kind in ("release", "debug")]
    builds = [b for b in builds if b.is_file()]
    if builds:
        return max(builds, key=lambda b: b.stat().st_mtime)
    if shutil.which("recell"):
        return Path(shutil.which("recell"))
    raise RecellError("no recell binary: run `cargo build --release` in the project root or set RECELL_BIN")


def run(*args: str | Path) -> str:
    """Runs recell; its error message becomes the exception's, its warnings are passed on."""
    result = subprocess.run([str(binary()), *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RecellError(result.stderr.strip() or f"recell {args[0]} failed with status {result.returncode}")
    for line in result.stderr.splitlines():
        if line.startswith("warning:"):
            print(line, file=sys.stderr)
    return result.stdout


def bundle_timing(bundle: Path) -> dict:
    """The bundle's name, frame rate, window, smoothing and the latency of its poses, as the server
    computes them (`recell bundle-info`)."""
    return json.loads(run("bundle-info", "--bundle", bundle))


def write_bvh(channels: np.ndarray, skeleton: Path, output: Path, fps: float = 30.0) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        values = Path(scratch) / "channels.npy"
        np.save(values, np.ascontiguousarray(channels, dtype=np.float32))
        run("bvh-write", "--skeleton", skeleton, "--channels", values, "--fps", str(fps), "-o", output)


def joint_positions(bvh: Path) -> np.ndarray:
    """World positions of every joint, shape (frames, joints, 3)."""
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "positions.npy"
        run("positions", bvh, "-o", out)
        positions = np.load(out)
    return positions.reshape(positions.shape[0], -1, 3)
