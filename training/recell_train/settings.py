"""What a training run can be told: `TrainConfig`, every setting of a run with its default and why it
is there (a run's config.json holds them all), and how ReCell's window and reading follow from them."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from recell_train.data import DataError
from recell_train.models import FUTURE, PAST

# The joints whose rotations move the wrists, on both sides: what `arm_loss_weight` weighs.
ARM_CHAIN = tuple(
    f"b_{side}_{joint}" for side in "lr" for joint in ("shoulder", "arm", "arm_twist", "forearm", "wrist")
)


@dataclass
class TrainConfig:
    seed: int = 2022
    latent: int = 60
    ae_epochs: int = 40
    ae_batch: int = 512
    recell_epochs: int = 30
    recell_batch: int = 128
    past_frames: int = PAST  # the window's frames before the centre
    future_frames: int = FUTURE  # and after it: the model's lookahead (latency), 0 for none
    # The Savitzky-Golay smoothing of the poses: its window, polynomial order and the frames it
    # reads ahead (window // 2 centred, down to 0: causal). Not trained: the bundle's
    # post-processing, kept with the run that chose it.
    smoothing_window: int = 9
    smoothing_order: int = 3
    smoothing_lookahead: int = 4
    sequence: int = 10  # frames a training sub-sequence rolls out auto-regressively
    stride: int = 5  # frames between sub-sequence starts
    sequences_per_epoch: int = 0  # 0: every sub-sequence each epoch; else a random sample of this many
    zeroing_epochs: int = 10  # epochs that zero the start and, with feedback_probability, the fed-back latent
    feedback_probability: float = 0.5
    no_transcript_share: float = 0.3  # sub-sequences trained with the text columns and the flag zeroed
    difference_loss_weight: float = 0.6
    # Weight of the same squared loss (values plus difference_loss_weight x frame differences) on the
    # decoded poses' arm channels (ARM_CHAIN), beside the one on the latents. The latents' loss weighs
    # every kept channel alike in the codec's [0, 1] space, where the synthetic corpus's 90 finger
    # channels hold 91 % of the variance and the 8 arm channels 4 %: the arms, which carry the gesture,
    # are then a small part of what ReCell learns (training/README.md). 0: the paper's loss alone.
    arm_loss_weight: float = 0.0
    # Weight of a squared loss on how fast each arm moves: the length of the frame difference of one
    # side's arm-chain channels of the decoded poses, predicted against true. It does not ask which way
    # the arm goes: a model unsure of a stroke's direction is paid by the squared losses above for the
    # mean of the directions, an arm that hardly moves, and by this one for moving as fast as the
    # speech says. Runs v38 and v38b (training/README.md): on real voices the hands moved at 2-5 cm/s,
    # slower than the default's 7, and stood still for seconds, while following the level better; off.
    speed_loss_weight: float = 0.0
    # Weight of a loss on how the arms' speeds are spread over a batch, whichever frames they fall on:
    # the mean squared difference of the sorted arm speeds (as above) of the predicted and the true
    # poses, the squared 1-D Wasserstein distance between the two samples. It asks the arms to move
    # fast as often as the truth's, not on which frame: the held-out wrist speed stayed at 52-66 % of the
    # truth's in every run with the squared losses alone, which pay a model unsure of a stroke's timing
    # for the slow average of its outcomes. Run v45 (training/README.md), weight 100 on v44's recipe:
    # held-out hands at 82-84 % of the truth's speed, speech-real followed best of any run, the
    # 17 unheard recordings a little less than the default; off by default until a default uses it.
    speed_distribution_loss_weight: float = 0.0
    feedback_noise: float = 0.0  # std of Gaussian noise on the fed-back latent while training
    # Per sub-sequence, a constant offset on MFCC 1.. (not the level, c0), Gaussian with this std in
    # units of each coefficient's spread: a microphone's or room's colouring of the voice adds a
    # constant to the cepstrum, so the model learns not to rely on the corpus's voices' timbre.
    channel_augmentation: float = 0.0
    # Per sub-sequence, the level's (c0's) swings about its mean over the window shrunk by a factor drawn
    # uniformly from [1 - this, 1]: real voices in rooms swing their level less from syllable to syllable
    # than the TTS voices, so the model might learn to gesture from a flatter loudness too. Run v32
    # (training/README.md): on real voices it moved no more and followed them less; off by default.
    level_contrast_augmentation: float = 0.0
    # The model reads of the MFCC only c0 (the level), with the transcript: `FrameEncoder`'s
    # timbre-blind form. The corpus times its gestures by the loudness alone, so the timbre can only
    # teach cues of its TTS voices. Run v23 (training/README.md): as good on the synthetic clips, no
    # better on real voices; off by default.
    timbre_blind: bool = False
    # `recell dataset --normalise-level`: a slow causal gain brings every voice to one speech level
    # before c0 (src/audio/level.rs); the bundle carries it to serving. Off: run v10 (training/README.md).
    normalise_level: bool = False
    learning_rate: float = 1e-3
    threads: int = 2
    selection_frames: int = 300  # frames of each held-out clip run freely after every epoch
    selection_motion_ratio: float = 0.7  # the kept epoch's arms move at least this much of the ground truth's

    def __post_init__(self) -> None:
        for name in ("past_frames", "future_frames"):
            if getattr(self, name) < 0:
                raise DataError(f"{name} = {getattr(self, name)}: a window's frames are 0 or more")
        window, order, lookahead = self.smoothing_window, self.smoothing_order, self.smoothing_lookahead
        if window % 2 == 0 or not 0 <= order < window:
            raise DataError(
                f"smoothing_window = {window}, smoothing_order = {order}: the window is odd, above the order"
            )
        if not 0 <= lookahead < window:
            raise DataError(
                f"smoothing_lookahead = {lookahead}: the {window}-frame filter reads 0 to {window - 1} ahead"
            )

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        try:
            values = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise DataError(f"{path}: {error}") from error
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise DataError(f"{path}: unknown settings {unknown}; known: {sorted(known)}")
        return cls(**values)


def recell_settings(config: dict) -> dict:
    """ReCell's window and reading from a run's settings (`TrainConfig` as a dict); weights from before a
    setting existed have the paper's window and read every column."""
    return {
        "past": config.get("past_frames", PAST),
        "future": config.get("future_frames", FUTURE),
        "timbre_blind": config.get("timbre_blind", False),
    }
