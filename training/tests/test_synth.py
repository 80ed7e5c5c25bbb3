"""The synthetic corpus: TTS word timings, the GENEA layout that `recell dataset`
reads, determinism, real recordings as speakers (their voiced stretches, the
validation recordings kept out), and motion that is continuous, planted,
conversational in magnitude, coupled to the speech and determined by it, with
a TTS voice or a real one speaking."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
import soundfile
from conftest import frames_in_words

from recell_train import recell
from recell_train.diagnose import current_animate, study_generator
from recell_train.evaluate import WRISTS, coupling, speeds
from recell_train.synth.__main__ import DEFAULT_REAL_SPEECH
from recell_train.synth.__main__ import main as synth_main
from recell_train.synth.corpus import SAMPLE_RATE, ClipPlan, converse, level_db, make_clip
from recell_train.synth.motion import FPS, HAND_SHAPES, Skeleton, animate, gesture_pose, hand_shape
from recell_train.synth.prosody import SpokenWord, analyse, speaking_mask
from recell_train.synth.real import RealSpeech, training_recordings, voiced_stretches
from recell_train.synth.tts import ESPEAK_VOICES, Synthesizer, Voice

SENTENCE = "Well, I think the old house was beautiful, and my friend painted the kitchen yesterday."


@pytest.mark.parametrize(
    "voice",
    [Voice("espeak", "en-us+f3", 1.1, 1.2), Voice("flite", "slt", 0.9, 1.1), Voice("festival", "kal_diphone", 1.2)],
    ids=lambda v: v.engine,
)
def test_engines_time_every_word(voice):
    utterance = Synthesizer().speak(SENTENCE, voice)
    assert len(utterance.words) == len(SENTENCE.split())
    starts = [w.start for w in utterance.words]
    assert starts == sorted(starts)
    for word in utterance.words:
        assert 0.0 <= word.start < word.end <= utterance.duration + 1e-3, word
    # Words fill most of the utterance: the timings are not all bunched at the start.
    assert utterance.words[-1].end > 0.7 * utterance.duration


def test_corpus_has_the_genea_layout_and_converts(tiny_corpus, tmp_path):
    summary = json.loads((tiny_corpus / "corpus.json").read_text())
    for record in summary["clip_list"]:
        for kind in ("wav", "tsv", "bvh"):
            assert (tiny_corpus / record["split"] / kind / f"{record['name']}.{kind}").is_file()
    assert {r["split"] for r in summary["clip_list"]} == {"trn", "val"}
    recell.run("dataset", tiny_corpus, "-o", tmp_path / "arrays", "--quiet")
    manifest = json.loads((tmp_path / "arrays" / "manifest.json").read_text())
    assert len(manifest["clips"]) == summary["clips"]
    for clip in manifest["clips"]:
        # Audio and motion of a synthetic clip have the same length to the frame.
        assert abs(clip["audio_frames"] - clip["motion_frames"]) <= 1


def test_real_voices_speak_only_in_training_clips_and_have_no_transcript(tiny_corpus):
    summary = json.loads((tiny_corpus / "corpus.json").read_text())
    assert summary["real_recordings"] and not set(summary["real_recordings"]) & set(VALIDATION_RECORDINGS)
    real = [r for r in summary["clip_list"] if r["speaker"] == "real recordings"]
    assert real and all(r["split"] == "trn" for r in real)
    for record in summary["clip_list"]:
        transcript = (tiny_corpus / record["split"] / "tsv" / f"{record['name']}.tsv").read_text()
        assert (transcript == "") == (record in real), record["name"]


def test_generation_is_deterministic(tiny_corpus, tmp_path, tiny_corpus_maker):
    again = tiny_corpus_maker(tmp_path / "again", jobs=1)
    for path in sorted((tiny_corpus / "trn").rglob("*.*")):
        assert path.read_bytes() == (again / path.relative_to(tiny_corpus)).read_bytes(), path


@pytest.mark.parametrize(
    "flags, complaint",
    [
        (["--reverb-share", "1.5"], "--reverb-share must be between 0 and 1, not 1.5"),
        (["--partner-share", "-0.5"], "--partner-share must be between 0 and 1, not -0.5"),
        (["--speaker-dbfs", "-12", "-30"], "--speaker-dbfs needs MIN <= MAX, not -12.0 -30.0"),
        (["--speaker-dbfs", "-30", "-2"], "--speaker-dbfs MAX -2.0 would clip"),
        (["--noise-snr", "30", "10"], "--noise-snr needs MIN <= MAX"),
        (["--loudness-contour", "-1"], "--loudness-contour must be 0 dB or more, not -1.0"),
        (["--beat-scale", "0"], "--beat-scale must be above 0, not 0.0"),
    ],
)
def test_bad_corpus_settings_are_named(tmp_path, flags, complaint):
    with pytest.raises(SystemExit) as stopped:
        synth_main(["--out", str(tmp_path / "corpus"), *flags])
    assert complaint in str(stopped.value)
    assert not (tmp_path / "corpus").exists(), "nothing is written"


VALIDATION_RECORDINGS = ["acoustic_corpus.wav", "cold_corpus.wav", "cold_corpus3.wav"]  # MFA's, with TextGrids


def test_recordings_with_a_transcript_are_kept_out_of_training(tmp_path):
    for name in ("kept.wav", "trained.wav", "trained_too.WAV", "kept.TextGrid", "notes.txt"):
        (tmp_path / name).touch()
    assert [p.name for p in training_recordings(tmp_path)] == ["trained.wav", "trained_too.WAV"]
    trained = {p.name for p in training_recordings(DEFAULT_REAL_SPEECH)}
    assert trained and not trained & set(VALIDATION_RECORDINGS)
    with pytest.raises(FileNotFoundError, match="no folder of real speech"):
        training_recordings(tmp_path / "missing")


def test_voiced_stretches_are_where_an_aligner_found_words(tmp_path):
    """On the three monologues whose words Montreal Forced Aligner timed (quiet, noisy recordings),
    the voiced stretches cover most of the words' frames and lie mostly inside words."""
    recalls, precisions = [], []
    for name in VALIDATION_RECORDINGS:
        wav = DEFAULT_REAL_SPEECH / name
        in_words = frames_in_words(wav, wav.with_suffix(".TextGrid"), tmp_path)
        samples, rate = soundfile.read(wav, dtype="float32")
        voiced = np.zeros(len(in_words), bool)
        for start, end in voiced_stretches(samples, rate):
            voiced[int(start * FPS) : int(end * FPS) + 1] = True
        recalls.append(voiced[in_words].mean())
        precisions.append(in_words[voiced].mean())
    assert np.mean(recalls) > 0.7 and np.mean(precisions) > 0.7, (recalls, precisions)


@pytest.fixture(scope="module")
def real_speech() -> RealSpeech:
    return RealSpeech(DEFAULT_REAL_SPEECH)


def speaker(kind: str, real_speech: RealSpeech) -> RealSpeech | None:
    """What `make_clip` takes for a clip spoken by a TTS voice (None) or a real recording."""
    return real_speech if kind == "real" else None


@pytest.fixture(scope="module", params=["tts", "real"])
def clip(request, skeleton_path, real_speech):
    plan = ClipPlan(clip_seconds=(30.0, 30.0), partner_share=1.0)
    skeleton = Skeleton.load(skeleton_path)
    return make_clip(np.random.default_rng(11), Synthesizer(), skeleton, plan, speaker(request.param, real_speech))


def joint_positions(channels: np.ndarray, skeleton_path: Path) -> np.ndarray:
    """The joints' positions for BVH channel values, through a scratch BVH file and `recell positions`."""
    with tempfile.TemporaryDirectory() as scratch:
        bvh = Path(scratch) / "clip.bvh"
        recell.write_bvh(channels, skeleton_path, bvh)
        return recell.joint_positions(bvh)


@pytest.fixture(scope="module")
def positions(clip, skeleton_path):
    return joint_positions(clip.channels, skeleton_path)


def joint(skeleton_path: Path, name: str) -> int:
    return Skeleton.load(skeleton_path).index(name)


def test_motion_is_continuous_and_feet_stay_planted(clip, positions, skeleton_path):
    assert clip.channels.shape == (int(clip.seconds * FPS), 83 * 6)
    step = np.linalg.norm(np.diff(positions, axis=0), axis=2) * FPS
    wrists = [joint(skeleton_path, n) for n in ("b_l_wrist", "b_r_wrist")]
    assert step[:, wrists].max() < 250.0, "wrists stay under 2.5 m/s"
    assert step.max() < 350.0, "no joint, fingertips included, moves faster than 3.5 m/s"
    rotations = clip.channels.reshape(len(clip.channels), 83, 6)[:, :, 3:]
    assert np.abs(np.diff(rotations, axis=0)).max() * FPS < 360.0, "no joint turns faster than 360 degrees a second"
    for foot in ("b_l_foot", "b_r_foot"):
        path = positions[:, joint(skeleton_path, foot)]
        assert np.ptp(path, axis=0).max() < 3.0, f"{foot} slides"


def speaker_frames(words: list[SpokenWord], frames: int, margin: float) -> np.ndarray:
    """Frames within `margin` seconds of one of the speaker's words."""
    mask = np.zeros(frames, bool)
    for word in words:
        mask[max(0, int((word.start - margin) * FPS)) : int((word.end + margin) * FPS) + 1] = True
    return mask


def test_motion_is_conversational_in_magnitude(clip, positions, skeleton_path):
    """While the speaker talks the wrists move at 25-60 cm/s and are rarely still; while they
    listen or nobody talks, at most about 10 cm/s."""
    speed = speeds(positions, [joint(skeleton_path, n) for n in WRISTS])  # step t -> t + 1
    speaking = speaker_frames(clip.words, len(positions), 0.0)[1:]
    far = ~speaker_frames(clip.words, len(positions), 1.0)[1:]
    assert speaking.any() and far.any()
    assert 25.0 <= speed[speaking].mean() <= 60.0
    assert (speed[speaking].max(axis=1) > 5.0).mean() > 0.75, "the hands move in most speaking frames"
    assert speed[far].mean() <= 10.0


def test_ground_truth_couples_motion_to_speech(skeleton_path, real_speech):
    """Hand speed follows the loudness of the mix (partner and noise included) as natural motion
    does: the coupling gain of `evaluate`, averaged over clips spoken by TTS voices and by real
    ones, is at least 0.35, and no worse than 0.3 for either kind (single clips range from about
    0.15 to 0.6, depending on how much of the clip the speaker talks)."""
    skeleton = Skeleton.load(skeleton_path)
    synth, plan = Synthesizer(), ClipPlan(clip_seconds=(40.0, 50.0))
    wrists = [joint(skeleton_path, n) for n in WRISTS]
    gains: dict[str, list[float]] = {"tts": [], "real": []}
    for kind, seed in [(kind, seed) for kind in gains for seed in range(4)]:
        clip = make_clip(np.random.default_rng([31, seed]), synth, skeleton, plan, speaker(kind, real_speech))
        positions = joint_positions(clip.channels, skeleton_path)
        gains[kind].append(coupling(level_db(clip.audio, SAMPLE_RATE, len(positions)), positions, wrists)["gain"])
    assert np.mean(gains["tts"] + gains["real"]) >= 0.35, gains
    assert min(np.mean(gains["tts"]), np.mean(gains["real"])) >= 0.3, gains


def test_relative_level_makes_the_motion_independent_of_the_clips_level(skeleton_path):
    """With `relative_level` a clip spoken 25 dB quieter (a far microphone) moves as the loud one
    does; without it the quiet clip's gestures shrink."""
    skeleton, synth = Skeleton.load(skeleton_path), Synthesizer()

    def channels(dbfs: float, relative: bool) -> np.ndarray:
        plan = ClipPlan(clip_seconds=(20.0, 20.0), speaker_dbfs=(dbfs, dbfs), relative_level=relative)
        return make_clip(np.random.default_rng(5), synth, skeleton, plan).channels

    def degrees_apart(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.abs(a - b).mean())

    relative = degrees_apart(channels(-16.0, True), channels(-41.0, True))
    absolute = degrees_apart(channels(-16.0, False), channels(-41.0, False))
    assert relative < 0.001 and absolute > 0.2, (relative, absolute)


def test_a_loudness_contour_reshapes_the_speakers_level_and_the_motion_follows_it(skeleton_path):
    """`loudness_contour_db` changes the level of the speaker's words, not what they say or when,
    by about its standard deviation, and the generator's motion still couples to the audio."""
    skeleton, synth = Skeleton.load(skeleton_path), Synthesizer()
    wrists = [joint(skeleton_path, n) for n in WRISTS]
    gains = []
    for seed in range(2):
        plans = [
            ClipPlan(clip_seconds=(30.0, 30.0), partner_share=0.0, relative_level=True, loudness_contour_db=db)
            for db in (0.0, 6.0)
        ]
        plain, contoured = (converse(np.random.default_rng([9, seed]), synth, plan) for plan in plans)
        assert plain.speaker_words == contoured.speaker_words
        in_words = speaking_mask(plain.speaker_words, plain.frames).astype(bool)
        change = (contoured.speaker_level_db - plain.speaker_level_db)[in_words]
        assert 3.0 < change.std() < 9.0, change.std()
        clip = make_clip(np.random.default_rng([9, seed]), synth, skeleton, plans[1])
        positions = joint_positions(clip.channels, skeleton_path)
        gains.append(coupling(level_db(clip.audio, SAMPLE_RATE, len(positions)), positions, wrists)["gain"])
    assert np.mean(gains) >= 0.3, gains


def test_the_beat_scale_sizes_the_strokes_and_nothing_else(skeleton_path):
    """`beat_scale` makes the hands faster while the speaker talks, about in proportion, and leaves
    what they do a second or more away from the speaker's words as it was."""
    skeleton, synth = Skeleton.load(skeleton_path), Synthesizer()
    talk = converse(np.random.default_rng(3), synth, ClipPlan(clip_seconds=(30.0, 30.0), partner_share=1.0))
    wrists = [joint(skeleton_path, n) for n in WRISTS]
    speaking = speaker_frames(talk.speaker_words, talk.frames, 0.0)[1:]
    far = ~speaker_frames(talk.speaker_words, talk.frames, 1.0)[1:]
    words, level, partner = talk.speaker_words, talk.speaker_level_db, talk.partner_words
    moved = {}
    for scale in (1.0, 1.3):
        channels = animate(skeleton, talk.frames, words, level, partner, np.random.default_rng(4), scale)
        moved[scale] = speeds(joint_positions(channels, skeleton_path), wrists)
    ratio = moved[1.3][speaking].mean() / moved[1.0][speaking].mean()
    assert 1.15 < ratio < 1.35, ratio
    assert far.any() and np.allclose(moved[1.3][far], moved[1.0][far], atol=0.05)


def test_the_partner_share_decides_which_clips_have_a_partner():
    """`partner_share` 0 gives the speaker alone (as a client's own microphone hears them), 1 a partner
    in every clip; the partner speaks while the speaker listens."""
    synth = Synthesizer()
    for share in (0.0, 1.0):
        plan = ClipPlan(clip_seconds=(12.0, 12.0), partner_share=share)
        talks = [converse(np.random.default_rng([7, seed]), synth, plan) for seed in range(3)]
        assert all((talk.info["partner"] is not None) == bool(share) for talk in talks), share
        assert any(talk.partner_words for talk in talks) == bool(share), share


def syllables(level: np.ndarray, start: float, count: int, db: float) -> list[int]:
    """Writes `count` syllables 0.35 s apart into a dB envelope: a 6 dB bump over a voiced floor."""
    centres = []
    for k in range(count):
        centre = int((start + 0.15 + 0.35 * k) * FPS)
        level[centre - 4 : centre + 5] = db - 6.0 + 6.0 * np.hanning(9)
        centres.append(centre)
    return centres


def test_phrase_choices_follow_its_loudness():
    """Strokes land on the syllables' loudness peaks; a phrase spoken louder gets a higher, wider
    gesture and a more open hand."""
    level = np.full(10 * FPS, -90.0)
    quiet = syllables(level, 1.0, 5, -32.0)
    loud = syllables(level, 5.0, 5, -18.0)
    words = [SpokenWord("word", 1.0 + 0.35 * k, 1.3 + 0.35 * k) for k in range(5)]
    words += [SpokenWord("word", 5.0 + 0.35 * k, 5.3 + 0.35 * k) for k in range(5)]
    first, second = analyse(words, level)
    assert [p.frame for p in first.peaks] == quiet and [p.frame for p in second.peaks] == loud
    assert first.emphasis < second.emphasis
    assert all(a.strength < b.strength for a, b in zip(first.peaks, second.peaks, strict=True))
    quiet_pose, loud_pose = gesture_pose(first, 1.0), gesture_pose(second, 1.0)
    assert loud_pose[0] > quiet_pose[0] and loud_pose[1] > quiet_pose[1], "raised higher and further forward"
    assert list(HAND_SHAPES).index(hand_shape(second.emphasis)) > list(HAND_SHAPES).index(hand_shape(first.emphasis))


def test_choices_follow_the_speech(skeleton_path):
    """Motion drawn twice for the same speech differs little: the speech determines most of where
    the wrists go, and the mean of the draws (what a squared loss learns) still moves."""
    skeleton = Skeleton.load(skeleton_path)
    study = study_generator(1, 3, 5, current_animate(skeleton), skeleton_path)
    assert study["determined_share"] > 0.7, study
    assert study["wrist_speed_mean_of_draws_cm_s"] > 0.8 * study["wrist_speed_one_draw_cm_s"], study


def test_every_listed_espeak_voice_exists():
    espeak = Synthesizer()
    for name in ESPEAK_VOICES:
        espeak.speak("Hello.", Voice("espeak", name))
