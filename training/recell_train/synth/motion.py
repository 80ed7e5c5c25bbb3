"""Procedural conversational motion on the GENEA 2022 skeleton.

The motion follows the speech it is made for, as `prosody` hears it. While the
speaker talks: a gesture unit per phrase (preparation into a gesture space,
beat strokes on the prominent syllables, a hold and a retraction at the
pause), whose hands, space and hand shape follow how loud the phrase is
spoken, and whose arm follows the loudness envelope in between strokes; head
nods on the syllable peaks and tilts per phrase; a forward torso lean. Always:
breathing, weight shift and slow sway, feet planted. While the partner talks or
nobody does: a relaxed rest pose with small listener movement and nods when
the partner's phrases end. Random draws are the speaker's habits, made once a
clip (`Style`); the preferred hand shows in the rest pose.

Angles are intrinsic ZXY Euler degrees as in the BVH channels; every layer is
built from smooth curves (minimum-jerk transitions, smooth noise, smooth
pulses), so the result is continuous, and joints are kept within limits. The
output is a (frames, channels) array in MOTION column order, deterministic for
a given random generator.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .prosody import Phrase, SpokenWord, analyse, level_to_unit, phrases_of, speaking_mask

FPS = 30
Z, X, Y = 0, 1, 2  # rotation channel order of every GENEA joint


@dataclass(frozen=True)
class Skeleton:
    names: list[str]
    offsets: np.ndarray  # (joints, 3)
    rest: np.ndarray  # (joints, 3) Z, X, Y degrees

    @classmethod
    def load(cls, path: Path) -> Skeleton:
        data = json.loads(path.read_text())
        joints = data["joints"]
        for joint in joints:
            if joint["channels"] != ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]:
                raise ValueError(f"{path}: joint {joint['name']} does not have the six GENEA channels")
        return cls(
            names=[j["name"] for j in joints],
            offsets=np.array([j["offset"] for j in joints], dtype=np.float64),
            rest=np.array([j.get("rest_rotation_zxy_deg", [0.0, 0.0, 0.0]) for j in joints], dtype=np.float64),
        )

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass
class Style:
    """Who is moving: the speaker's habits, drawn once per clip. What they do with a
    phrase follows from the phrase itself (`prosody.analyse`)."""

    amplitude: float
    preferred_hand: str  # "left" or "right": one-handed gestures use it
    two_hand_emphasis: float  # phrases spoken at least this emphatically take both hands
    rest_arm_drop: float  # degrees the arms hang from horizontal
    rest_elbow: float
    lean: float  # forward torso lean while speaking, degrees
    head_activity: float
    tilt_side: float  # +1 or -1: which way the head tilts into a phrase
    sway: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Style:
        return cls(
            amplitude=rng.uniform(0.85, 1.15),
            preferred_hand="right" if rng.random() < 0.7 else "left",
            two_hand_emphasis=rng.uniform(0.55, 0.75),
            rest_arm_drop=rng.uniform(68.0, 78.0),
            rest_elbow=rng.uniform(10.0, 20.0),
            lean=rng.uniform(1.0, 4.0),
            head_activity=rng.uniform(0.8, 1.2),
            tilt_side=1.0 if rng.random() < 0.5 else -1.0,
            sway=rng.uniform(0.5, 1.5),
        )


def min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


class Knots:
    """Keyframes in time order, joined by minimum-jerk transitions."""

    MIN_GAP = 0.1  # seconds between knots: no transition is faster than this

    def __init__(self, start: np.ndarray) -> None:
        self.times = [0.0]
        self.values = [np.asarray(start, dtype=np.float64)]

    @property
    def last_time(self) -> float:
        return self.times[-1]

    @property
    def last_value(self) -> np.ndarray:
        return self.values[-1]

    def add(self, time: float, value: np.ndarray) -> None:
        """Adds a knot, moved later if it would come too soon after the last one."""
        self.times.append(max(time, self.times[-1] + self.MIN_GAP))
        self.values.append(np.asarray(value, dtype=np.float64))

    def curve(self, frame_times: np.ndarray) -> np.ndarray:
        """The value at each frame time; held before the first knot and after the last."""
        out = np.empty((len(frame_times), *self.values[0].shape))
        out[:] = self.values[0]
        for (t0, v0), (t1, v1) in zip(
            zip(self.times, self.values, strict=True), zip(self.times[1:], self.values[1:], strict=True), strict=False
        ):
            inside = frame_times >= t0
            u = min_jerk((frame_times[inside] - t0) / (t1 - t0))
            out[inside] = v0 + (v1 - v0) * u[:, None]
        return out


def smooth_noise(rng: np.random.Generator, frames: int, seconds: float, dims: int = 1) -> np.ndarray:
    """Unit-variance noise with a correlation time of about `seconds`."""
    sigma = seconds * FPS
    pad = int(4 * sigma) + 1
    noise = gaussian_filter1d(rng.standard_normal((frames + 2 * pad, dims)), sigma, axis=0, mode="wrap")
    noise = noise[pad:-pad]
    return noise / (noise.std(axis=0, keepdims=True) + 1e-9)


def pulse(frame_times: np.ndarray, onset: float, rise: float, fall: float) -> np.ndarray:
    """A smooth bump: up over `rise` seconds from `onset`, back down over `fall`."""
    t = frame_times - onset
    up = min_jerk(t / rise)
    down = 1.0 - min_jerk((t - rise) / fall)
    return np.where(t < rise, up, down)


ARRIVAL_SPEED = 120.0  # degrees a second, on average, of preparations and retractions
HOLD_SECONDS = 0.3  # a gesture is held this long past its phrase's last word
RETRACT_GAP = 0.9  # seconds: a shorter pause to the next unit keeps the hands up
STROKE = np.array([-6.0, -4.0, 0.0, -20.0, 15.0])  # a beat in the five arm deltas of `gesture_pose`
MIN_UNIT_SECONDS = 0.4  # shorter phrases get a nod, not a gesture


def transition_seconds(start: np.ndarray, end: np.ndarray) -> float:
    """How long a preparation or retraction takes: joints travel at ARRIVAL_SPEED on average
    (a minimum-jerk peak of 1.9 times that), never faster than 0.45 s."""
    degrees = float(np.max(np.abs(end[:5] - start[:5])))
    return max(0.45, degrees / ARRIVAL_SPEED)


HAND_SHAPES = {
    # finger curl relative to the relaxed rest hand: (index, middle, ring, pinky, thumb)
    "relaxed": (1.0, 1.0, 1.0, 1.0, 1.0),
    "cupped": (1.5, 1.5, 1.5, 1.5, 1.2),
    "open": (0.25, 0.25, 0.3, 0.35, 0.6),
    "point": (0.05, 1.9, 2.0, 2.0, 1.4),
}
FINGERS = ["index", "middle", "ring", "pinky", "thumb"]


def hand_shape(emphasis: float) -> str:
    """Quiet phrases keep the hand relaxed; the louder, the more open, and pointing at the loudest."""
    return list(HAND_SHAPES)[min(3, int(emphasis * 3.6))]


def gesture_pose(phrase: Phrase, amplitude: float) -> np.ndarray:
    """Where a phrase's gesture goes, in anatomical terms: (raise the arm sideways, swing it
    forward, turn the palm up, bend the elbow, drop the hand), degrees from rest. The more
    emphatic the phrase, the higher, further forward and more open; long phrases reach further."""
    e, length = phrase.emphasis, min(phrase.seconds, 3.0) / 3.0
    return np.array(
        [
            (4.0 + 16.0 * e) * amplitude,
            (12.0 + 20.0 * e + 8.0 * length) * amplitude,
            -10.0 + 30.0 * e,
            (60.0 + 35.0 * e) * min(amplitude, 1.1),
            15.0 - 20.0 * e,
        ]
    )


@dataclass
class Unit:
    """A phrase's gesture: the phrase, its arm pose and its hand shape."""

    phrase: Phrase
    pose: np.ndarray
    shape: str


class Animator:
    def __init__(
        self, skeleton: Skeleton, frames: int, rng: np.random.Generator, style: Style, beat_scale: float
    ) -> None:
        self.skeleton = skeleton
        self.frames = frames
        self.rng = rng
        self.style = style
        self.beat_scale = beat_scale
        self.times = np.arange(frames) / FPS
        self.angles = np.repeat(skeleton.rest[None], frames, axis=0)  # (frames, joints, 3)
        self.j = skeleton.index

    def add(self, joint: str, axis: int, curve: np.ndarray) -> None:
        self.angles[:, self.j(joint), axis] += curve

    # ---- layers ----

    def rest_pose(self) -> None:
        """Arms hanging relaxed; the preferred arm a little more bent, so a model that sees the
        pose can tell which hand this speaker gestures with."""
        s = self.style
        for side, sign in [("l", -1.0), ("r", 1.0)]:
            preferred = s.preferred_hand[0] == side
            self.add(f"b_{side}_arm", Z, np.full(self.frames, sign * s.rest_arm_drop))
            self.add(f"b_{side}_arm", Y, np.full(self.frames, sign * 8.0))
            self.add(f"b_{side}_forearm", Y, np.full(self.frames, sign * (s.rest_elbow + (12.0 if preferred else 0.0))))
            self.add(f"b_{side}_arm_twist", X, np.full(self.frames, sign * -10.0))

    def breathing(self) -> None:
        rate = self.rng.uniform(0.18, 0.3)
        phase = np.cumsum(2 * np.pi * rate * (1 + 0.15 * smooth_noise(self.rng, self.frames, 4.0)[:, 0]) / FPS)
        breath = np.sin(phase)
        self.add("b_spine1", X, -0.5 * breath)
        self.add("b_spine2", X, -0.6 * breath)
        self.add("b_l_shoulder", Z, 0.6 * breath)
        self.add("b_r_shoulder", Z, -0.6 * breath)

    def sway(self) -> None:
        s = self.style.sway
        noise = smooth_noise(self.rng, self.frames, 6.0, dims=3)
        roll, yaw, pitch = 1.6 * s * noise[:, 0], 2.5 * s * noise[:, 1], 0.8 * s * noise[:, 2]
        self.add("b_root", Z, roll)
        self.add("b_root", Y, yaw)
        self.add("b_root", X, pitch)
        # The legs take the pelvis roll and pitch back, so the feet stay planted.
        for leg in ["b_l_upleg", "b_r_upleg"]:
            self.add(leg, Z, -roll)
            self.add(leg, X, -pitch)
        self.add("b_spine0", Z, -0.6 * roll)
        self.add("b_spine1", Y, -0.4 * yaw)

    def torso_lean(self, speaking: np.ndarray) -> None:
        lean = self.style.lean * gaussian_filter1d(speaking, 0.6 * FPS)
        self.add("b_spine1", X, 0.5 * lean)
        self.add("b_spine2", X, 0.5 * lean)
        self.add("b_neck0", X, -0.3 * lean)

    def head(self, phrases: list[Phrase], partner_words: list[SpokenWord]) -> None:
        """Nods on the syllable peaks, a tilt into each phrase, small drift, and while the
        partner talks a nod or two where their phrases end."""
        a = self.style.head_activity
        drift = smooth_noise(self.rng, self.frames, 2.5, dims=3)
        nod = np.zeros(self.frames)
        tilt = np.zeros(self.frames)
        for phrase in phrases:
            for peak in phrase.peaks:
                nod += (2.0 + 4.0 * peak.strength) * pulse(self.times, peak.frame / FPS - 0.1, 0.15, 0.35)
            tilt += (
                self.style.tilt_side
                * (2.0 + 4.0 * phrase.emphasis)
                * pulse(self.times, phrase.start - 0.2, 0.5, max(phrase.seconds, 0.3) + 0.6)
            )
        for phrase in phrases_of(partner_words, gap=0.5):
            for k in range(2 if phrase.seconds > 1.5 else 1):
                nod += 3.0 * pulse(self.times, phrase.end + 0.15 + 0.45 * k, 0.22, 0.3)
        self.add("b_head", X, a * (nod + 1.5 * drift[:, 0]))
        self.add("b_neck0", X, a * 0.4 * nod)
        self.add("b_head", Z, a * (tilt + 1.5 * drift[:, 1]))
        self.add("b_head", Y, a * 5.0 * drift[:, 2])
        self.add("b_neck0", Y, a * 2.0 * drift[:, 2])

    def gestures(self, phrases: list[Phrase], level_db: np.ndarray) -> None:
        """A unit for every phrase long enough to carry one: both hands when it is spoken
        emphatically (or is long), else the preferred hand."""
        sides: dict[str, list[Unit]] = {"l": [], "r": []}
        for phrase in phrases:
            if phrase.seconds < MIN_UNIT_SECONDS or not phrase.peaks:
                continue
            unit = Unit(phrase, gesture_pose(phrase, self.style.amplitude), hand_shape(phrase.emphasis))
            both = phrase.emphasis >= self.style.two_hand_emphasis or phrase.seconds > 2.4
            for side in ["l", "r"] if both else [self.style.preferred_hand[0]]:
                sides[side].append(unit)
        envelope = level_to_unit(gaussian_filter1d(level_db, 4.0))
        for side, sign in [("l", -1.0), ("r", 1.0)]:
            self._arm(side, sign, sides[side], envelope)

    def _arm(self, side: str, sign: float, units: list[Unit], envelope: np.ndarray) -> None:
        """One arm and its hand: keyframes for the gesture units, beat strokes on their
        syllable peaks, and between strokes the arm rising and falling with the loudness.

        Knot values are the five arm deltas of `gesture_pose`, the five finger curls (1 = the
        relaxed rest hand) and how engaged the arm is (0 at rest, 1 in a gesture), so arm and
        hand move together.
        """
        relaxed = np.concatenate([np.zeros(5), np.ones(len(FINGERS)), [0.0]])
        knots = Knots(relaxed)
        beats = np.zeros((self.frames, 5))
        for index, unit in enumerate(units):
            phrase = unit.phrase
            gesture = np.concatenate([unit.pose, HAND_SHAPES[unit.shape], [1.0]])
            reach = transition_seconds(knots.last_value, gesture)
            knots.add(max(phrase.start - reach, knots.last_time + 0.05), knots.last_value)
            knots.add(max(phrase.start, knots.last_time + reach), gesture)
            hold_until = max(phrase.end + HOLD_SECONDS, knots.last_time + 0.05)
            following = units[index + 1].phrase.start if index + 1 < len(units) else np.inf
            knots.add(hold_until, knots.last_value)
            if following - hold_until > RETRACT_GAP:
                knots.add(hold_until + 1.2 * transition_seconds(gesture, relaxed), relaxed)
            for peak in phrase.peaks:
                # Each beat lands a little differently; its fastest moment is on the syllable.
                strength = self.beat_scale * self.style.amplitude * (0.5 + 0.8 * peak.strength)
                direction = STROKE + self.rng.normal(0.0, [1.5, 1.5, 2.0, 3.0, 2.0])
                stroke = pulse(self.times, peak.frame / FPS - 0.1, 0.18, 0.3)
                beats += strength * stroke[:, None] * direction[None]
        curves = knots.curve(self.times)
        arm, curl, engaged = curves[:, :5] + beats, curves[:, 5:10], curves[:, 10]
        follow = engaged * (envelope - 0.5)
        arm[:, 0] += 8.0 * self.style.amplitude * follow
        arm[:, 3] += 12.0 * self.style.amplitude * follow
        arm += 1.2 * smooth_noise(self.rng, self.frames, 1.5, dims=5)
        # For the left arm (sign -1) raising is +Z, swinging forward and bending the elbow are -Y,
        # dropping the hand is +Y; the right arm mirrors it.
        self.add(f"b_{side}_arm", Z, -sign * arm[:, 0])
        self.add(f"b_{side}_arm", Y, sign * arm[:, 1])
        self.add(f"b_{side}_arm_twist", X, -sign * arm[:, 2])
        self.add(f"b_{side}_forearm", Y, sign * arm[:, 3])
        self.add(f"b_{side}_wrist", Y, -sign * arm[:, 4])
        self._hand(side, curl)

    def _hand(self, side: str, curl: np.ndarray) -> None:
        for finger_index, finger in enumerate(FINGERS):
            for joint in [n for n in self.skeleton.names if n.startswith(f"b_{side}_{finger}")]:
                j = self.j(joint)
                self.angles[:, j, :] = self.skeleton.rest[j][None] * curl[:, finger_index, None]

    def limits(self) -> None:
        bounds = {
            "b_l_arm": ([-88.0, -15.0, -80.0], [5.0, 30.0, 25.0]),
            "b_r_arm": ([-5.0, -15.0, -25.0], [88.0, 30.0, 80.0]),
            "b_l_forearm": ([-10.0, -40.0, -135.0], [10.0, 40.0, 0.0]),
            "b_r_forearm": ([-10.0, -40.0, 0.0], [10.0, 40.0, 135.0]),
            "b_head": ([-25.0, -20.0, -35.0], [25.0, 30.0, 35.0]),
        }
        for joint, (low, high) in bounds.items():
            j = self.j(joint)
            self.angles[:, j, :] = np.clip(self.angles[:, j, :], low, high)


def animate(
    skeleton: Skeleton,
    frames: int,
    speaker_words: list[SpokenWord],
    level_db: np.ndarray,
    partner_words: list[SpokenWord],
    rng: np.random.Generator,
    beat_scale: float = 1.0,
) -> np.ndarray:
    """BVH channel values (frames, 6 x joints) for a clip of `frames` frames.

    `level_db` holds the loudness of the speaker's own track per frame, in dB; `beat_scale` sizes every
    beat stroke (1: the generator's own strokes).
    """
    style = Style.draw(rng)
    animator = Animator(skeleton, frames, rng, style, beat_scale)
    phrases = analyse(speaker_words, level_db)
    animator.rest_pose()
    animator.breathing()
    animator.sway()
    animator.torso_lean(speaking_mask(phrases, frames))
    animator.head(phrases, partner_words)
    animator.gestures(phrases, level_db)
    animator.limits()
    angles = gaussian_filter1d(animator.angles, 1.0, axis=0, mode="nearest")
    channels = np.empty((frames, len(skeleton.names), 6))
    channels[:, :, :3] = skeleton.offsets[None]
    channels[:, 0, :3] = 0.0  # body_world stays at the origin: feet planted
    channels[:, :, 3:] = angles
    return channels.reshape(frames, -1)
