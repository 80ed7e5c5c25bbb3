"""python -m recell_train.train --data DIR --out RUN_DIR: train the windowed
auto-encoder, then ReCell on its latents.

DIR is a GENEA-layout folder (converted with `recell dataset` into
RUN_DIR/arrays first) or a `recell dataset` output. RUN_DIR receives
config.json (every setting of the run), log.jsonl (losses per epoch),
loss.png, checkpoint.pt (the latest epoch: a stopped run resumes from it),
epochs/recell-NN.pt (every ReCell epoch's weights, which `recell_train.export
--epoch NN` bundles in place of the kept one) and, when both models are
trained, weights.pt for `recell_train.export`.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from recell_train import data as data_module
from recell_train import loss_plot
from recell_train.data import Corpus, DataError, PoseCodec
from recell_train.models import ReCell, WindowedAutoEncoder, overlap_average
from recell_train.recell import RecellError
from recell_train.settings import ARM_CHAIN, TrainConfig, recell_settings

WEIGHTS_FORMAT = "recell.weights.v1"


def add_transcript_flag(speech: np.ndarray, supplied: bool = True) -> np.ndarray:
    """The model's input: speech features plus a column saying whether a transcript is supplied (1) or not (0)."""
    flag = np.full((len(speech), 1), 1.0 if supplied else 0.0, np.float32)
    return np.concatenate([speech, flag], axis=1)


def model_input(clip: data_module.ClipArrays, mfcc_columns: int) -> np.ndarray:
    """A training clip's features with the transcript flag: a clip whose transcript has no words has
    none (the synthetic corpus's real-voice clips), so its flag is 0 throughout; else 1."""
    return add_transcript_flag(clip.speech, supplied=bool(np.any(clip.speech[:, mfcc_columns:])))


def triples(unit_poses: np.ndarray) -> np.ndarray:
    """(frames, width) -> (frames - 2, 3, width): the inputs of latents 0 .. frames - 3."""
    return np.stack([unit_poses[:-2], unit_poses[1:-1], unit_poses[2:]], axis=1)


class Run:
    """A training run in its folder, resumable from its checkpoint."""

    def __init__(self, out: Path, corpus: Corpus, config: TrainConfig) -> None:
        self.out, self.corpus, self.config = out, corpus, config
        torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        trn = corpus.split("trn")
        self.codec = PoseCodec.fit([c.pose for c in trn])
        self.mfcc_mean, self.mfcc_std = data_module.mfcc_statistics([c.speech for c in trn], corpus.mfcc_columns)
        self.feature_width = corpus.mfcc_columns + corpus.text_columns + 1
        self.ae = WindowedAutoEncoder(self.codec.width, config.latent)
        channels = corpus.manifest["pose_channels"]
        self.arm_columns = [i for i, k in enumerate(self.codec.kept) if channels[k].split(".")[0] in ARM_CHAIN]
        self.arm_sides = [
            [i for i in self.arm_columns if channels[self.codec.kept[i]].startswith(f"b_{side}_")] for side in "lr"
        ]
        self.recell = ReCell(
            self.feature_width,
            self.mfcc_mean.astype(np.float32),
            self.mfcc_std.astype(np.float32),
            config.latent,
            **recell_settings(dataclasses.asdict(config)),
        )
        self.ae_optimizer = torch.optim.Adam(self.ae.parameters(), lr=config.learning_rate)
        self.recell_optimizer = torch.optim.Adam(self.recell.parameters(), lr=config.learning_rate)
        self.stage, self.epoch = "ae", 0
        self.best_ae: dict | None = None  # the auto-encoder epoch of lowest validation loss, with its weights
        self.best: dict | None = None  # the epoch kept by the free-running check, with its ReCell weights
        self.started = time.time()
        self.seconds_before = 0.0

    # ---- checkpoints ----

    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        state = {
            "stage": self.stage,
            "epoch": self.epoch,
            "ae": self.ae.state_dict(),
            "recell": self.recell.state_dict(),
            "ae_optimizer": self.ae_optimizer.state_dict(),
            "recell_optimizer": self.recell_optimizer.state_dict(),
            "best_ae": self.best_ae,
            "best": self.best,
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": self.rng.bit_generator.state,
            "seconds": self.seconds_before + time.time() - self.started,
            "data_manifest": self.corpus.manifest,  # what `--ae-from` checks a later run's data against
        }
        temporary = self.checkpoint_path.with_suffix(".tmp")
        torch.save(state, temporary)
        temporary.replace(self.checkpoint_path)

    def resume(self) -> None:
        if not self.checkpoint_path.is_file():
            return
        try:
            state = torch.load(self.checkpoint_path, weights_only=False)
            self.ae.load_state_dict(state["ae"])
            self.recell.load_state_dict(state["recell"])
            self.ae_optimizer.load_state_dict(state["ae_optimizer"])
            self.recell_optimizer.load_state_dict(state["recell_optimizer"])
        except Exception as error:  # torch raises many kinds for a damaged file
            raise DataError(f"{self.checkpoint_path}: cannot resume from this checkpoint ({error})") from error
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.stage, self.epoch, self.seconds_before = state["stage"], state["epoch"], state["seconds"]
        self.best_ae, self.best = state.get("best_ae"), state.get("best")  # absent before selection existed
        print(f"resuming {self.out} at {self.stage} epoch {self.epoch}", flush=True)

    def take_auto_encoder(self, source: Path) -> None:
        """Starts ReCell from the trained auto-encoder of `source`, a run on the same data (the corpus
        manifest its checkpoint records equals this corpus's, so the codec and the latents are the
        same): this run skips its own auto-encoder epochs. A run resumed past its start keeps what it has."""
        if (self.stage, self.epoch) != ("ae", 0):
            return
        try:
            state = torch.load(source / "checkpoint.pt", weights_only=False)
        except OSError as error:
            raise DataError(f"--ae-from {source}: not a training run ({error})") from error
        if "data_manifest" not in state:
            raise DataError(f"--ae-from {source}: its checkpoint does not say what data it was trained on")
        if state["data_manifest"] != self.corpus.manifest:
            raise DataError(
                f"--ae-from {source}: trained on other data (its corpus's manifest differs from "
                f"{self.corpus.root / 'manifest.json'})"
            )
        if state["stage"] == "ae":
            raise DataError(f"--ae-from {source}: its auto-encoder is still training (epoch {state['epoch']})")
        self.ae.load_state_dict(state["ae"])
        self.best_ae = state["best_ae"]
        self.stage, self.epoch = "recell", 0
        self.save_checkpoint()
        print(f"auto-encoder of {source} (its epoch {self.best_ae['epoch']}); training ReCell only", flush=True)

    def log(self, **record) -> None:
        with (self.out / "log.jsonl").open("a") as log:
            log.write(json.dumps(record) + "\n")

    # ---- auto-encoder ----

    def ae_data(self, split: str) -> torch.Tensor:
        clips = [c for c in self.corpus.split(split) if len(c.pose) >= 3]
        if not clips:
            return torch.zeros(0, 3, self.codec.width)
        return torch.from_numpy(np.concatenate([triples(self.codec.encode(c.pose)) for c in clips]))

    def train_ae(self) -> None:
        train, val = self.ae_data("trn"), self.ae_data("val")
        while self.stage == "ae" and self.epoch < self.config.ae_epochs:
            self.ae.train()
            order = torch.from_numpy(self.rng.permutation(len(train)))
            total, batches = 0.0, 0
            bar = tqdm(
                order.split(self.config.ae_batch),
                desc=f"auto-encoder {self.epoch + 1}/{self.config.ae_epochs}",
                leave=False,
            )
            for index in bar:
                batch = train[index]
                loss = nn.functional.mse_loss(self.ae(batch), batch)
                self.ae_optimizer.zero_grad()
                loss.backward()
                self.ae_optimizer.step()
                total, batches = total + loss.item(), batches + 1
                bar.set_postfix(loss=f"{total / batches:.5f}")
            val_loss = self.ae_validation(val)
            self.epoch += 1
            if val_loss is not None and (self.best_ae is None or val_loss < self.best_ae["val_loss"]):
                self.best_ae = {"epoch": self.epoch, "val_loss": val_loss, "ae": copy.deepcopy(self.ae.state_dict())}
            self.log(stage="ae", epoch=self.epoch, train_loss=total / batches, val_loss=val_loss)
            print(f"auto-encoder epoch {self.epoch}: train {total / batches:.5f} val {val_loss}", flush=True)
            self.save_checkpoint()
        if self.stage == "ae":
            # Its validation loss jumps about from epoch to epoch; ReCell learns the latents of the best one.
            if self.best_ae is not None:
                self.ae.load_state_dict(self.best_ae["ae"])
            self.stage, self.epoch = "recell", 0
            self.save_checkpoint()

    @torch.no_grad()
    def ae_validation(self, val: torch.Tensor) -> float | None:
        if len(val) == 0:
            return None
        self.ae.eval()
        return float(nn.functional.mse_loss(self.ae(val), val))

    # ---- ReCell ----

    @torch.no_grad()
    def latents(self, clip) -> torch.Tensor:
        self.ae.eval()
        return self.ae.encode(torch.from_numpy(triples(self.codec.encode(clip.pose))))

    def sequences(self, split: str) -> tuple[list, list, list, np.ndarray]:
        """Padded features and latents per clip, and (clip, start) of every sub-sequence."""
        features, latents, starts = [], [], []
        length = self.config.sequence
        for clip in self.corpus.split(split):
            if len(clip.speech) - 2 < length:
                continue
            padding = ((self.recell.past, self.recell.future + 2), (0, 0))
            padded = np.pad(model_input(clip, self.corpus.mfcc_columns), padding)
            features.append(torch.from_numpy(padded))
            latents.append(self.latents(clip))
            count = len(latents[-1])
            starts += [(len(features) - 1, s) for s in range(0, count - length + 1, self.config.stride)]
        return features, latents, starts, np.array(starts, dtype=np.int64).reshape(-1, 2)

    def batch(self, features, latents, chosen: np.ndarray, augment: bool):
        """Features, target latents and the latent before each of a batch of sub-sequences; `augment`
        (training) drops the transcript of `no_transcript_share` of them and colours their voices."""
        length = self.config.sequence
        window = length + self.recell.window - 1
        x = torch.stack([features[c][s : s + window] for c, s in chosen])
        target = torch.stack([latents[c][s : s + length] for c, s in chosen])
        previous = torch.stack([latents[c][s - 1] if s > 0 else torch.zeros(self.config.latent) for c, s in chosen])
        if augment:
            no_text = torch.from_numpy(self.rng.random(len(chosen)) < self.config.no_transcript_share)
            text = slice(self.corpus.mfcc_columns, self.feature_width)
            x[no_text, :, text] = 0.0
            if self.config.channel_augmentation:  # no draws when off: earlier runs' draws stay as they were
                x[:, :, 1 : self.corpus.mfcc_columns] += self.channel_offsets(len(chosen))
            if self.config.level_contrast_augmentation:
                x[:, :, 0] = self.flattened_level(x[:, :, 0])
        return x, target, previous

    def flattened_level(self, level: torch.Tensor) -> torch.Tensor:
        """(count, frames) c0 with its swings about each window's mean over the clip's own frames (not
        the zero padding at its ends) shrunk by a factor per window (`level_contrast_augmentation`)."""
        inside = level != 0.0
        mean = (level * inside).sum(dim=1, keepdim=True) / inside.sum(dim=1, keepdim=True).clamp(min=1)
        low = 1.0 - self.config.level_contrast_augmentation
        factor = torch.from_numpy(self.rng.uniform(low, 1.0, (len(level), 1)).astype(np.float32))
        return torch.where(inside, mean + factor * (level - mean), level)

    def channel_offsets(self, count: int) -> torch.Tensor:
        """(count, 1, mfcc - 1): a constant offset of MFCC 1.. per sub-sequence (`channel_augmentation`)."""
        spread = torch.from_numpy(self.mfcc_std[1:].astype(np.float32))
        draws = torch.from_numpy(self.rng.standard_normal((count, 1, len(spread))).astype(np.float32))
        return self.config.channel_augmentation * spread * draws

    def rollout(self, x, target, previous, training: bool) -> torch.Tensor:
        """Predicted latents of a batch of sub-sequences, fed back step by step."""
        config = self.config
        steps = x.shape[1] - self.recell.window + 1
        zeroing = training and self.epoch < config.zeroing_epochs
        centres = self.recell.centres(self.recell.encoder(x), steps)
        fed = torch.zeros_like(previous) if zeroing else previous
        predictions = []
        for k in range(steps):
            z = self.recell.step(centres[:, k], fed)
            predictions.append(z)
            if training:
                swap = (torch.rand(len(z)) < config.feedback_probability)[:, None]
                fed = torch.where(swap, torch.zeros_like(z) if zeroing else target[:, k], z)
                if config.feedback_noise:
                    fed = fed + config.feedback_noise * torch.randn_like(fed)
            else:
                fed = z
        return torch.stack(predictions, dim=1)

    def loss(self, predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """On (batch, frames, latent) latents, and with `arm_loss_weight`, `speed_loss_weight` and
        `speed_distribution_loss_weight` on the arms of the poses they decode to."""
        value = self.squared_with_differences(predicted, target)
        config = self.config
        if config.arm_loss_weight or config.speed_loss_weight or config.speed_distribution_loss_weight:
            poses = [self.ae.decode(z)[:, :, 1] for z in (predicted, target)]
            if config.arm_loss_weight:
                arms = [p[:, :, self.arm_columns] for p in poses]
                value = value + config.arm_loss_weight * self.squared_with_differences(*arms)
            if config.speed_loss_weight or config.speed_distribution_loss_weight:
                speeds = [self.arm_speeds(p) for p in poses]
                if config.speed_loss_weight:
                    value = value + config.speed_loss_weight * nn.functional.mse_loss(*speeds)
                if config.speed_distribution_loss_weight:
                    spread = [s.flatten().sort().values for s in speeds]
                    value = value + config.speed_distribution_loss_weight * nn.functional.mse_loss(*spread)
        return value

    def arm_speeds(self, poses: torch.Tensor) -> torch.Tensor:
        """(batch, frames - 1, 2): how far each arm's chain moves from frame to frame in the codec's unit
        space, whichever way it goes, from (batch, frames, width) poses."""
        steps = [poses[:, :, side].diff(dim=1) for side in self.arm_sides]
        # The small constant keeps the gradient of the length finite for an arm that stands still.
        return torch.stack([step.square().sum(dim=-1).add(1e-8).sqrt() for step in steps], dim=-1)

    def squared_with_differences(self, predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """MSE of (batch, frames, width) values plus `difference_loss_weight` x the MSE of their frame differences."""
        value = nn.functional.mse_loss(predicted, target)
        difference = nn.functional.mse_loss(predicted.diff(dim=1), target.diff(dim=1))
        return value + self.config.difference_loss_weight * difference

    def train_recell(self) -> None:
        features, latents, _, starts = self.sequences("trn")
        val_features, val_latents, _, val_starts = self.sequences("val")
        if len(starts) == 0:
            raise DataError(f"no training clip is longer than {self.config.sequence + 2} frames")
        self.ae.requires_grad_(False)  # ReCell learns under the trained auto-encoder, which `loss` may decode through
        while self.stage == "recell" and self.epoch < self.config.recell_epochs:
            self.recell.train()
            order = self.rng.permutation(len(starts))
            if self.config.sequences_per_epoch:
                order = order[: self.config.sequences_per_epoch]
            total, batches = 0.0, 0
            chunks = np.array_split(order, max(1, len(order) // self.config.recell_batch))
            bar = tqdm(chunks, desc=f"recell {self.epoch + 1}/{self.config.recell_epochs}", leave=False)
            for chunk in bar:
                x, target, previous = self.batch(features, latents, starts[chunk], augment=True)
                loss = self.loss(self.rollout(x, target, previous, training=True), target)
                self.recell_optimizer.zero_grad()
                loss.backward()
                self.recell_optimizer.step()
                total, batches = total + loss.item(), batches + 1
                bar.set_postfix(loss=f"{total / batches:.5f}")
            val_loss = self.recell_validation(val_features, val_latents, val_starts)
            check = self.free_running_check(val_features, val_latents)
            self.epoch += 1
            self.save_epoch_weights()
            self.keep_if_best(check)
            self.log(stage="recell", epoch=self.epoch, train_loss=total / batches, val_loss=val_loss, **(check or {}))
            print(f"recell epoch {self.epoch}: train {total / batches:.5f} val {val_loss} {check or ''}", flush=True)
            self.save_checkpoint()
        self.stage = "done"
        self.save_checkpoint()

    @torch.no_grad()
    def recell_validation(self, features, latents, starts) -> float | None:
        if len(starts) == 0:
            return None
        self.recell.eval()
        losses = []
        for chunk in np.array_split(starts, max(1, len(starts) // 256)):
            x, target, previous = self.batch(features, latents, chunk, augment=False)
            losses.append(float(self.loss(self.rollout(x, target, previous, training=False), target)) * len(chunk))
        return sum(losses) / len(starts)

    @torch.no_grad()
    def free_running_check(self, features, latents) -> dict | None:
        """The held-out clips run freely from a zero start for `selection_frames` frames: the
        latent MSE against the ground truth, and how much the arms of the decoded poses move
        (`arm_motion`) relative to those of the ground truth's decoded latents."""
        frames = self.config.selection_frames
        chosen = [i for i, z in enumerate(latents) if len(z) >= frames]
        if not chosen:
            return None
        self.recell.eval()
        self.ae.eval()
        x = torch.stack([features[i][: frames + self.recell.window - 1] for i in chosen])
        target = torch.stack([latents[i][:frames] for i in chosen])
        predicted = self.rollout(x, target, torch.zeros(len(chosen), self.config.latent), training=False)

        def motion(z: torch.Tensor) -> float:
            return arm_motion(self.ae.decode(z).numpy(), self.arm_columns or list(range(self.codec.width)))

        return {
            "free_mse": float(nn.functional.mse_loss(predicted, target)),
            "motion_ratio": motion(predicted) / motion(target),
        }

    def save_epoch_weights(self) -> None:
        """This epoch's ReCell weights, so that an epoch can be chosen after the run by a measure
        the run does not compute (real recordings, training/README.md)."""
        path = epoch_weights_path(self.out, self.epoch)
        path.parent.mkdir(exist_ok=True)
        torch.save(self.recell.state_dict(), path)

    def keep_if_best(self, check: dict | None) -> None:
        """Keeps the epoch with the lowest free-running MSE among those that move at least
        `selection_motion_ratio` as much as the ground truth; while none does, the one that
        moves most. The squared loss alone favours the still, average pose."""
        if check is None:
            return
        moves = check["motion_ratio"] >= self.config.selection_motion_ratio
        key = (moves, -check["free_mse"] if moves else check["motion_ratio"])
        if self.best is None or key > tuple(self.best["key"]):
            self.best = {"epoch": self.epoch, "key": key, **check, "recell": copy.deepcopy(self.recell.state_dict())}

    # ---- result ----

    def save_weights(self) -> Path:
        manifest = self.corpus.manifest
        weights = {
            "format": WEIGHTS_FORMAT,
            "config": dataclasses.asdict(self.config),
            "ae": self.ae.state_dict(),
            "recell": self.best["recell"] if self.best else self.recell.state_dict(),
            "codec": self.codec.to_json(),
            "mfcc_mean": self.mfcc_mean.tolist(),
            "mfcc_std": self.mfcc_std.tolist(),
            "feature_width": self.feature_width,
            "dataset": {
                key: manifest[key]
                for key in ("fps", "mfcc", "speech_columns", "vocabulary", "skeleton", "pose_channels")
            },
            "provenance": {
                "data": str(self.corpus.root),
                "clips": {split: len(self.corpus.split(split)) for split in ("trn", "val")},
                "training_seconds": round(self.seconds_before + time.time() - self.started, 1),
                "machine": f"{cpu_name()}, {torch.get_num_threads()} threads",
                "torch": torch.__version__,
                "selected_epoch": {k: v for k, v in self.best.items() if k in ("epoch", "free_mse", "motion_ratio")}
                if self.best
                else None,
                "selected_ae_epoch": self.best_ae["epoch"] if self.best_ae else None,
            },
        }
        path = self.out / "weights.pt"
        torch.save(weights, path)
        return path


def arm_motion(decoded: np.ndarray, columns: list[int]) -> float:
    """How much the arms move in (clips, steps, 3, width) decodings: the mean absolute frame-to-frame
    change of `columns` once each clip's decodings are overlap-averaged, as the output is. Read before
    the averaging, the decodings' disagreement from step to step (which it cancels) would count as
    motion: it made the model's poses "move" twice as much as the truth's while its wrists moved
    half as fast (training/README.md, run v42x)."""
    averaged = np.stack([overlap_average(clip) for clip in decoded])[:, :, columns]
    return float(np.abs(np.diff(averaged, axis=1)).mean())


def epoch_weights_path(run: Path, epoch: int) -> Path:
    return run / "epochs" / f"recell-{epoch:02d}.pt"


def saved_epochs(run: Path) -> list[int]:
    """The ReCell epochs whose weights `run` saved (epoch_weights_path)."""
    return sorted(int(path.stem.removeprefix("recell-")) for path in (run / "epochs").glob("recell-*.pt"))


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="GENEA-layout folder or `recell dataset` output")
    parser.add_argument("--out", type=Path, required=True, help="run folder (created; resumed if it holds a run)")
    parser.add_argument("--config", type=Path, help="JSON file of TrainConfig settings to override")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="override single settings")
    parser.add_argument(
        "--ae-from",
        type=Path,
        metavar="RUN",
        help="start from the trained auto-encoder of RUN (a run on the same data) and train ReCell only",
    )
    args = parser.parse_args(argv)
    try:
        run_training(args)
    except (DataError, RecellError) as error:
        sys.exit(f"error: {error}")


def parse_setting(kind: type, value: str):
    """A `--set` value as its setting's type; booleans are `true` or `false`."""
    if kind is bool:
        if value not in ("true", "false"):
            raise ValueError(value)
        return value == "true"
    return kind(value)


def run_training(args) -> Path:
    config = TrainConfig.load(args.config) if args.config else TrainConfig()
    for assignment in args.set:
        name, _, value = assignment.partition("=")
        if name not in {f.name for f in dataclasses.fields(TrainConfig)}:
            raise DataError(f"--set {assignment}: unknown setting {name!r}")
        kind = type(getattr(config, name))
        try:
            parsed = parse_setting(kind, value)
        except ValueError as error:
            raise DataError(f"--set {assignment}: not a valid {kind.__name__} for {name}") from error
        config = dataclasses.replace(config, **{name: parsed})
    args.out.mkdir(parents=True, exist_ok=True)
    config_path = args.out / "config.json"
    if config_path.is_file() and json.loads(config_path.read_text()) != dataclasses.asdict(config):
        raise DataError(f"{config_path}: this run was started with other settings; use a new --out")
    config_path.write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    corpus = data_module.load(data_module.prepare(args.data, args.out / "arrays", config.normalise_level))
    run = Run(args.out, corpus, config)
    run.resume()
    if args.ae_from is not None:
        run.take_auto_encoder(args.ae_from)
    run.train_ae()
    run.train_recell()
    loss_plot.plot_losses(args.out, config)
    path = run.save_weights()
    print(f"weights in {path}", flush=True)
    return path


if __name__ == "__main__":
    main()
