"""A training run's loss.png: the auto-encoder's and ReCell's train and
validation losses per epoch (log scale), and ReCell's free-running check on the
held-out clips (latent MSE and motion against the ground truth's), read from
the run's log.jsonl."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from recell_train.settings import TrainConfig


def recell_loss_title(config: TrainConfig) -> str:
    """The ReCell loss panel's title: the terms this run's loss had."""
    arms = f" + {config.arm_loss_weight:g} x the same on the arms" if config.arm_loss_weight else ""
    return f"ReCell (MSE + {config.difference_loss_weight:g} diff MSE{arms}), {config.sequence} frames"


def plot_losses(out: Path, config: TrainConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
    for ax, stage, title in zip(
        axes, ["ae", "recell"], ["auto-encoder (MSE)", recell_loss_title(config)], strict=False
    ):
        rows = [r for r in records if r["stage"] == stage]
        for key in ("train_loss", "val_loss"):
            points = [(r["epoch"], r[key]) for r in rows if r[key] is not None]
            if points:
                ax.plot(*zip(*points, strict=True), label=key.replace("_loss", ""))
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        if ax.lines:  # a run that took its auto-encoder from another has no auto-encoder epochs
            ax.legend(fontsize=8)
    checked = [r for r in records if r["stage"] == "recell" and "free_mse" in r]
    if checked:
        epochs = [r["epoch"] for r in checked]
        axes[2].plot(epochs, [r["free_mse"] for r in checked], label="latent MSE")
        axes[2].plot(epochs, [r["motion_ratio"] for r in checked], label="motion / ground truth")
        axes[2].set_title("ReCell running freely on held-out clips", fontsize=9)
        axes[2].set_xlabel("epoch")
        axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=90)
    plt.close(fig)
