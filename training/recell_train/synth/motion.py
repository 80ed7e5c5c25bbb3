"""Procedural conversational motion on the GENEA 2022 skeleton.

The motion follows the speech it is made for. While the speaker talks: gesture
units over phrases (preparation into a gesture space, beat strokes timed to the
onsets of stressed words, retraction to rest at the end of the phrase), one- or
two-handed with varied hand shapes, amplitude following the loudness of the
speech; head nods on stressed words and tilts per phrase; a forward torso
lean. Always: breathing, weight shift and slow sway, feet planted. While the
partner talks or nobody does: a relaxed rest pose with small listener
movement and back-channel nods.

Angles are intrinsic ZXY Euler degrees as in the BVH channels; every layer is
built from smooth curves (minimum-jerk transitions, smooth noise, smooth
pulses), so the result is continuous, and joints are kept within limits. The
output is a (frames, channels) array in MOTION column order, deterministic for
a given random generator.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

FPS = 30
Z, X, Y = 0, 1, 2  # rotation channel order of every GENEA joint

FUNCTION_WORDS = {
    "a",
    "an",
    "the",
    "and",
    "but",
    "or",
    "so",
    "to",
    "of",
    "in",
    "on",
    "at",
    "for",
    "with",
    "is",
    "was",
    "it",
    "i",
    "you",
    "we",
    "he",
    "she",
    "they",
    "my",
    "our",
    "his",
    "her",
    "that",
    "this",
    "do",
    "did",
    "be",
    "if",
    "as",
    "by",
    "from",
    "up",
    "all",
    "me",
    "us",
    "them",
    "then",
    "when",
    "have",
    "has",
    "had",
    "not",
    "no",
}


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


@dataclass(frozen=True)
class SpokenWord:
    text: str
    start: float
    end: float


@dataclass
class Style:
    """Who is moving: drawn once per clip."""

    gesture_rate: float  # share of phrases that get a gesture unit
    amplitude: float
    preferred_hand: str  # "left" or "right"
    two_handed: float  # share of two-handed units
    rest_arm_drop: float  # degrees the arms hang from horizontal
    rest_elbow: float
    lean: float  # forward torso lean while speaking, degrees
    head_activity: float
    sway: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Style:
        return cls(
            gesture_rate=rng.uniform(0.55, 0.95),
            amplitude=rng.uniform(0.7, 1.3),
            preferred_hand="right" if rng.random() < 0.7 else "left",
            two_handed=rng.uniform(0.15, 0.45),
            rest_arm_drop=rng.uniform(68.0, 78.0),
            rest_elbow=rng.uniform(10.0, 25.0),
            lean=rng.uniform(1.0, 4.0),
            head_activity=rng.uniform(0.6, 1.3),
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


@dataclass
class Phrase:
    words: list[SpokenWord]
    start: float = field(init=False)
    end: float = field(init=False)

    def __post_init__(self) -> None:
        self.start, self.end = self.words[0].start, self.words[-1].end


def phrases_of(words: list[SpokenWord], gap: float = 0.22, longest: float = 3.0) -> list[Phrase]:
    """Words grouped where the speaker pauses, and long runs cut into pieces."""
    groups: list[list[SpokenWord]] = []
    for word in sorted(words, key=lambda w: w.start):
        if groups and word.start - groups[-1][-1].end < gap and word.end - groups[-1][0].start < longest:
            groups[-1].append(word)
        else:
            groups.append([word])
    return [Phrase(g) for g in groups]


def transition_seconds(start: np.ndarray, end: np.ndarray, rng: np.random.Generator) -> float:
    """How long a preparation or retraction takes: joints travel at about 100-140 degrees a
    second on average (a minimum-jerk peak of 1.9 times that), never faster than 0.45 s."""
    degrees = float(np.max(np.abs(end[:5] - start[:5])))
    return max(0.45, degrees / rng.uniform(100.0, 140.0))


def is_stressed(word: SpokenWord) -> bool:
    text = word.text.lower().strip(".,!?'")
    return len(text) >= 4 and text not in FUNCTION_WORDS


HAND_SHAPES = {
    # finger curl relative to the relaxed rest hand: (index, middle, ring, pinky, thumb)
    "open": (0.25, 0.25, 0.3, 0.35, 0.6),
    "relaxed": (1.0, 1.0, 1.0, 1.0, 1.0),
    "point": (0.05, 1.9, 2.0, 2.0, 1.4),
    "cupped": (1.5, 1.5, 1.5, 1.5, 1.2),
}
FINGERS = ["index", "middle", "ring", "pinky", "thumb"]


class Animator:
    def __init__(self, skeleton: Skeleton, frames: int, rng: np.random.Generator, style: Style) -> None:
        self.skeleton = skeleton
        self.frames = frames
        self.rng = rng
        self.style = style
        self.times = np.arange(frames) / FPS
        self.angles = np.repeat(skeleton.rest[None], frames, axis=0)  # (frames, joints, 3)
        self.j = skeleton.index

    def add(self, joint: str, axis: int, curve: np.ndarray) -> None:
        self.angles[:, self.j(joint), axis] += curve

    # ---- layers ----

    def rest_pose(self) -> None:
        s = self.style
        for side, sign in [("l", -1.0), ("r", 1.0)]:
            self.add(f"b_{side}_arm", Z, np.full(self.frames, sign * s.rest_arm_drop))
            self.add(f"b_{side}_arm", Y, np.full(self.frames, sign * 8.0))
            self.add(f"b_{side}_forearm", Y, np.full(self.frames, sign * s.rest_elbow))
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

    def head(self, phrases: list[Phrase], loudness: np.ndarray, partner_words: list[SpokenWord]) -> None:
        a = self.style.head_activity
        drift = smooth_noise(self.rng, self.frames, 2.5, dims=3)
        nod = np.zeros(self.frames)
        tilt = np.zeros(self.frames)
        for phrase in phrases:
            for word in phrase.words:
                if is_stressed(word) and self.rng.random() < 0.55:
                    strength = self.rng.uniform(3.0, 7.0) * (0.6 + 0.6 * loudness[self._frame(word.start)])
                    nod += strength * pulse(self.times, word.start - 0.05, 0.15, 0.35)
            tilt_target = self.rng.uniform(-5.0, 5.0)
            tilt += tilt_target * pulse(self.times, phrase.start - 0.2, 0.5, max(phrase.end - phrase.start, 0.3) + 0.6)
        for word in partner_words:
            if self.rng.random() < 0.12:
                for k in range(self.rng.integers(1, 3)):
                    nod += self.rng.uniform(2.0, 5.0) * pulse(self.times, word.end + 0.1 + 0.45 * k, 0.22, 0.3)
        self.add("b_head", X, a * (nod + 1.5 * drift[:, 0]))
        self.add("b_neck0", X, a * 0.4 * nod)
        self.add("b_head", Z, a * (tilt + 1.5 * drift[:, 1]))
        self.add("b_head", Y, a * 5.0 * drift[:, 2])
        self.add("b_neck0", Y, a * 2.0 * drift[:, 2])

    def gestures(self, phrases: list[Phrase], loudness: np.ndarray) -> None:
        units = [p for p in phrases if self.rng.random() < self.style.gesture_rate and p.end - p.start > 0.25]
        sides = {"l": [], "r": []}  # per side: list of (start, end, pose, hand shape)
        for unit in units:
            if self.rng.random() < self.style.two_handed:
                hands = ["l", "r"]
            else:
                preferred = self.style.preferred_hand[0]
                hands = [preferred if self.rng.random() < 0.75 else ("l" if preferred == "r" else "r")]
            pose = self._gesture_pose()
            shape = list(HAND_SHAPES)[self.rng.choice(len(HAND_SHAPES), p=[0.35, 0.3, 0.15, 0.2])]
            for side in hands:
                sides[side].append((unit, pose, shape))
        for side, sign in [("l", -1.0), ("r", 1.0)]:
            self._arm(side, sign, sides[side], loudness)

    def _gesture_pose(self) -> np.ndarray:
        """Deltas from rest in anatomical terms: (raise the arm sideways, swing it forward, turn
        the palm, bend the elbow, drop the hand), in degrees; `_arm` maps them to channels."""
        s = self.style
        return np.array(
            [
                self.rng.uniform(3.0, 22.0) * s.amplitude,
                self.rng.uniform(8.0, 35.0) * s.amplitude,
                self.rng.uniform(-15.0, 25.0),
                self.rng.uniform(55.0, 100.0) * min(s.amplitude, 1.1),
                self.rng.uniform(-10.0, 20.0),
            ]
        )

    def _arm(self, side: str, sign: float, units: list, loudness: np.ndarray) -> None:
        """One arm and its hand: keyframes for the gesture units plus beat strokes.

        Knot values are the five arm deltas of `_gesture_pose` followed by the five finger
        curls (1 = the relaxed rest hand), so arm and hand move together.
        """
        relaxed = np.concatenate([np.zeros(5), np.ones(len(FINGERS))])
        knots = Knots(relaxed)
        beats = np.zeros((self.frames, 5))
        for index, (unit, pose, shape) in enumerate(units):
            gesture = np.concatenate([pose, HAND_SHAPES[shape]])
            reach = transition_seconds(knots.last_value, gesture, self.rng)
            knots.add(max(unit.start - reach, knots.last_time + 0.05), knots.last_value)
            knots.add(max(unit.start, knots.last_time + reach), gesture)
            # Each beat of a unit lands somewhere a little different in the gesture space.
            for word in unit.words[1:]:
                if is_stressed(word) and word.start - knots.last_time > 0.4:
                    drift = self.rng.normal(0.0, [5.0, 7.0, 6.0, 10.0, 6.0])
                    knots.add(word.start, gesture + np.concatenate([drift, np.zeros(len(FINGERS))]))
            hold_until = max(unit.end + self.rng.uniform(0.15, 0.5), knots.last_time + 0.05)
            following = units[index + 1][0].start if index + 1 < len(units) else np.inf
            knots.add(hold_until, knots.last_value)
            if following - hold_until > 0.9:  # retract to rest unless the next unit follows at once
                knots.add(hold_until + 1.2 * transition_seconds(gesture, relaxed, self.rng), relaxed)
            # Arriving in the gesture space is the first stroke; beats follow on later words.
            last_beat = unit.start
            for word in unit.words:
                if not is_stressed(word) or word.start - last_beat < 0.3:
                    continue
                last_beat = word.start
                strength = self.style.amplitude * np.clip(0.4 + 0.8 * loudness[self._frame(word.start)], 0.3, 1.2)
                # The stroke peaks just after the word's onset, the fastest moment of a gesture.
                stroke = pulse(self.times, word.start - 0.12, 0.18, 0.3)
                beats += strength * stroke[:, None] * np.array([-5.0, -3.0, 0.0, -16.0, 14.0])[None]
        curves = knots.curve(self.times)
        arm, curl = curves[:, :5] + beats, curves[:, 5:]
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

    def _frame(self, seconds: float) -> int:
        return int(np.clip(round(seconds * FPS), 0, self.frames - 1))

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
    loudness: np.ndarray,
    partner_words: list[SpokenWord],
    rng: np.random.Generator,
) -> np.ndarray:
    """BVH channel values (frames, 6 x joints) for a clip of `frames` frames.

    `loudness` holds the speaker's loudness per frame, 0 (silent) to about 1.
    """
    style = Style.draw(rng)
    animator = Animator(skeleton, frames, rng, style)
    phrases = phrases_of(speaker_words)
    speaking = np.zeros(frames)
    for phrase in phrases:
        speaking[int(phrase.start * FPS) : int(phrase.end * FPS) + 1] = 1.0
    animator.rest_pose()
    animator.breathing()
    animator.sway()
    animator.torso_lean(speaking)
    animator.head(phrases, loudness, partner_words)
    animator.gestures(phrases, loudness)
    animator.limits()
    angles = gaussian_filter1d(animator.angles, 1.0, axis=0, mode="nearest")
    channels = np.empty((frames, len(skeleton.names), 6))
    channels[:, :, :3] = skeleton.offsets[None]
    channels[:, 0, :3] = 0.0  # body_world stays at the origin: feet planted
    channels[:, :, 3:] = angles
    return channels.reshape(frames, -1)
