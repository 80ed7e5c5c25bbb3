"""python -m recell_train.card --bundle DIR --corpus CORPUS [--latency-table TABLE.md]: write the
bundle's MODEL_CARD.md from what the bundle and its corpus record (bundle.json, metrics.json and
speech-metrics.json from recell_train.evaluate --data and --speech, voices-metrics.json where it was evaluated
on the set of recell_train.voices too, corpus.json from the generator),
with the latency table of recell_train.latency when one is given, and copy the run's loss curves
beside it. --only-latency and --only-real-voices rewrite one section of an existing card instead."""

from __future__ import annotations

import argparse
import json
import shutil
from collections import Counter
from pathlib import Path

from recell_train import recell

METRIC_ROWS = [
    ("acceleration_cm_s2", "average acceleration, upper body (cm/s²)"),
    ("jerk_cm_s3", "average jerk, upper body (cm/s³)"),
    ("wrist_jerk_cm_s3", "average jerk, wrists (cm/s³)"),
    ("wrist_speed_mean_cm_s", "mean wrist speed (cm/s)"),
    ("wrist_speed_speaking_cm_s", "mean wrist speed while the speaker talks (cm/s)"),
    ("hellinger_wrist_speed_vs_natural", "Hellinger distance of wrist-speed histograms to natural (0 best)"),
    ("frozen_longest_s", "longest frozen stretch while the speaker talks (s)"),
    ("beat_consistency", "beat consistency with audio onsets (σ 0.1 s)"),
    ("coupling_matched", "speech–motion coupling r, own audio"),
    ("coupling_mismatched", "speech–motion coupling r, shifted audio"),
    ("coupling_gain", "coupling gain (matched − mismatched)"),
]


def corpus_section(corpus: dict) -> str:
    """The card's description of the corpus; a mixed one (`recell_train.mix`) part by part."""
    if "parts" not in corpus:
        return single_corpus_section(corpus)
    parts = corpus["parts"]
    lines = [f"- {len(parts)} synthetic corpora together (`python -m recell_train.mix`), {corpus['hours']} h:"]
    for number, part in enumerate(parts, start=1):
        lines.append(f"  - corpus {number}:")
        lines += ["    " + line for line in single_corpus_section(part).splitlines()]
    return "\n".join(lines) + "\n"


def single_corpus_section(corpus: dict) -> str:
    engines = Counter(c["speaker"].split(":")[0] for c in corpus["clip_list"])
    partner = sum(1 for c in corpus["clip_list"] if c["partner"])
    noisy = sum(1 for c in corpus["clip_list"] if "noise_snr_db" in c)
    limited = sum(1 for c in corpus["clip_list"] if "band_limited_hz" in c)
    splits = Counter(c["split"] for c in corpus["clip_list"])
    return (
        f"- {corpus['clips']} clips ({splits['trn']} trn, {splits['val']} val), {corpus['hours']} h of audio, of which "
        f"{corpus['speaker_speech_hours']} h are the target speaker's words and {corpus['partner_speech_hours']} h "
        f"a partner's; generated in {corpus['generation_seconds']} s with seed {corpus['seed']}.\n"
        f"- Speaker voices by engine: " + ", ".join(f"{n} {e}" for e, n in sorted(engines.items())) + ".\n"
        f"- {partner_clause(partner)}; {noisy} have background noise (white, pink or brown, SNR 15–40 dB); "
        f"{limited} are band-limited to 8 kHz; every sentence has its own level (−6 to +3 dB).\n"
        f"- {level_clause(corpus)}\n"
    )


def partner_clause(partner_clips: int) -> str:
    if not partner_clips:
        return "No clip holds partner speech (the target speaker talks alone)"
    return (
        f"{partner_clips} clips hold partner speech (another voice, 14–24 dB quieter, not in the transcript; the "
        "target speaker listens)"
    )


def level_clause(corpus: dict) -> str:
    """The speaker's level and what the motion follows of it (synth/corpus.py; older corpora record less)."""
    low, high = corpus.get("speaker_dbfs", (-22.0, -16.0))
    clause = f"The speaker's level over their speech is drawn from {low:g} to {high:g} dBFS per clip"
    if corpus.get("relative_level"):
        clause += "; the motion follows the level relative to the speaker's own median, not how near the microphone was"
    if corpus.get("loudness_contour_db"):
        clause += (
            f"; the speaker's track rises and falls by a slow random gain ({corpus['loudness_contour_db']:g} dB"
            " standard deviation), which the motion follows"
        )
    return clause + "."


def metrics_table(metrics: dict, modes: list[tuple[str, str]]) -> str:
    lines = ["| metric | " + " | ".join(label for _, label in modes) + " |", "|---" * (len(modes) + 1) + "|"]
    for key, label in METRIC_ROWS:
        values = [metrics[mode].get(key) for mode, _ in modes]
        if any(v is not None for v in values):
            lines.append(f"| {label} | " + " | ".join("–" if v is None else str(v) for v in values) + " |")
    return "\n".join(lines)


VALIDATION_MODES = [
    ("natural", "ground truth"),
    ("with_transcript", "model, with transcript"),
    ("audio_only", "model, audio only"),
]
SPEECH_MODES = [
    ("audio_only", "audio only, every recording"),
    ("transcribed_audio_only", "audio only, those with words"),
    ("with_transcript", "with transcript, those with words"),
]


def heard(recordings: dict, corpus: dict) -> str:
    """Which of the evaluation's recordings the model heard in training (the corpus's real voices)."""
    trained_on = set(corpus.get("real_recordings", [])) & set(recordings)
    if not trained_on:
        return "which the model never heard"
    return (
        f"{len(trained_on)} of which were among its training speech (the corpus's real voices; those with word "
        "transcripts never were)"
    )


# evaluate --speech outputs a card reports, with what each set is: ../shared/data/speech-real (the recordings the
# issue named), and the larger real-voice validation set of `recell_train.voices`
SPEECH_EVALUATIONS = [
    ("speech-metrics.json", ""),
    ("voices-metrics.json", "the real-voice validation set of `python -m recell_train.voices`: "),
]


def speech_section(bundle: Path, corpus: dict) -> str:
    """The tables of metrics on real recordings, one for each set the bundle was evaluated on."""
    sections = [speech_table(bundle / name, intro, corpus) for name, intro in SPEECH_EVALUATIONS]
    sections = [section for section in sections if section]
    if not sections:
        return "Not evaluated on real recordings (`python -m recell_train.evaluate --speech DIR`)."
    return "\n\n".join(sections)


def speech_table(path: Path, intro: str, corpus: dict) -> str | None:
    if not path.is_file():
        return None
    speech = json.loads(path.read_text())
    recordings = speech["recordings"]
    seconds = sum(r["seconds"] for r in recordings.values())
    with_words = sum(1 for r in recordings.values() if r["transcript"])
    return (
        f"On {intro}{len(recordings)} real recordings of human speech ({seconds / 60:.1f} min, "
        f"`{Path(speech['data']).name}`; {with_words} with word transcripts), {heard(recordings, corpus)}, computed by "
        f"`python -m recell_train.evaluate --speech` (`{path.name}` beside this card holds every "
        "recording's figures):\n\n" + metrics_table(speech, SPEECH_MODES)
    )


def quality_remark(metrics: dict) -> str:
    """Plain sentences on how much the model moves, and how closely with the speech, against its ground truth."""
    natural, model = metrics["natural"], metrics["with_transcript"]
    ratio = model["wrist_speed_mean_cm_s"] / natural["wrist_speed_mean_cm_s"]
    remark = f"With the transcript, the model's wrists move at {ratio:.0%} of the ground truth's mean speed"
    if natural.get("coupling_gain") and model.get("coupling_gain") is not None:
        coupled = model["coupling_gain"] / natural["coupling_gain"]
        remark += f" and its coupling gain is {coupled:.0%} of the ground truth's"
    if ratio < 0.5:
        return (
            remark + ": it stays close to the mean pose and gestures far less than its training data (the "
            "regression to the mean of a model trained with a mean-squared loss, and a short CPU training run). "
            "Treat this bundle as a working default for the plumbing, not as a good gesture model."
        )
    return remark + "."


def level_line(audio: dict) -> str:
    """What the bundle does to the input level (its `audio.level`, src/audio/level.rs)."""
    level = audio.get("level")
    if level is None:
        return "The input level is not normalised: the model hears speech as loud as it is sent."
    return (
        f"The input level is normalised first, in training and serving alike (`audio.level`): a slow causal gain"
        f" brings the speech level to {level['target_db']:g} dB mean mel power, within"
        f" ±{level['max_gain_db']:g} dB, remembering {level['time_constant_seconds']:g} s of speech."
    )


def reading_line(config: dict) -> str:
    """What a timbre-blind model reads of the MFCC (`settings.TrainConfig.timbre_blind`); nothing otherwise."""
    if not config.get("timbre_blind"):
        return ""
    return (
        "Timbre-blind: of the MFCC the model reads only c0, the level (the frame encoder zeroes c1-c25 after"
        " standardising them, in training and in the graph alike), so its motion keys to the loudness and the"
        " transcript, not to the colour of the voices it was trained on.\n"
    )


def loss_terms(config: dict) -> str:
    """What ReCell's loss adds to the latents' MSE: the frame differences, and the arm loss where the run
    had one (`settings.TrainConfig.arm_loss_weight`)."""
    terms = f"{config['difference_loss_weight']} × MSE of frame differences"
    weight = config.get("arm_loss_weight", 0.0)
    if weight:
        terms += f", on the latents and, {weight} times, on the arm chain's channels of the decoded poses"
    return terms


def schedule(config: dict) -> str:
    zeroing = f"zeroing schedule (the fed-back latent zeroed with p = {config['feedback_probability']}"
    noise = config.get("feedback_noise", 0.0)
    zeroing += f"; Gaussian noise of standard deviation {noise} added to whatever is fed back)" if noise else ")"
    if config["recell_epochs"] <= config["zeroing_epochs"]:
        return zeroing + " in every epoch"
    return (
        f"{zeroing} for the first {config['zeroing_epochs']} epochs, then teacher forcing with "
        f"p = {config['feedback_probability']}"
    )


def selection_line(provenance: dict) -> str:
    selected = provenance.get("selected_epoch")
    ae_epoch = provenance.get("selected_ae_epoch")
    autoencoder = f"The auto-encoder is that of epoch {ae_epoch}, the lowest validation loss. " if ae_epoch else ""
    if not selected:
        return autoencoder + "The ReCell weights are those of the last epoch."
    if selected.get("chosen_after_the_run"):
        return autoencoder + (
            f"The ReCell weights are those of epoch {selected['epoch']}, chosen after the run (`export --epoch`; "
            "training/README.md says on what)."
        )
    return autoencoder + (
        f"The ReCell weights are those of epoch {selected['epoch']}, kept by the free-running check after every "
        f"epoch (held-out clips run freely from a zero start: the lowest latent MSE among epochs whose arms "
        f"move at least {provenance['config']['selection_motion_ratio']} as much as the ground truth's; this one: "
        f"MSE {selected['free_mse']:.4f}, motion ratio {selected['motion_ratio']:.2f})."
    )


REAL_VOICES_HEADING = "### Real voices\n"
LOOKAHEAD_HEADING = "## Lookahead and latency\n"
LIMITS_HEADING = "## Limits\n"


def lookahead_section(timing: dict, latency_table: Path | None) -> str:
    """How far the model looks ahead and what its poses wait for (`recell.bundle_timing`); the table of
    all bundles if given."""
    window, smoothing, frames = timing["window"], timing["smoothing"], timing["latency_frames"]
    text = (
        f"The model reads {window['past']} frames of speech before each frame and {window['future']} after it; "
        f"its poses are smoothed by a Savitzky–Golay filter of {smoothing['window']} frames and order "
        f"{smoothing['order']} that reads {smoothing['lookahead']} frames ahead. So a pose leaves "
        f"{frames} frames ({timing['latency_ms']:.0f} ms) after the end of its frame's audio, plus "
        "what the server adds (`latency_frames` in `ready` and `GET /v1/model`)."
    )
    if latency_table is not None:
        text += (
            "\n\nThe bundles trained the same way with other windows, and the shipped ones, measured the same way "
            "(`python -m recell_train.latency`; training/README.md says how each was made and on which clips):\n\n"
            + latency_table.read_text().strip()
        )
    return text


def rewrite_section(bundle: Path, heading: str, next_heading: str, section: str) -> Path:
    """Replaces what stands between `heading` and `next_heading` in the bundle's card, and nothing else."""
    path = bundle / "MODEL_CARD.md"
    card = path.read_text()
    start, end = card.index(heading) + len(heading), card.index(next_heading)
    path.write_text(card[:start] + section + "\n\n" + card[end:])
    return path


def update_lookahead(bundle: Path, latency_table: Path) -> Path:
    """Rewrites only the *Lookahead and latency* section of the bundle's card, with a new table: for a bundle
    whose corpus and run are no longer at hand when other bundles are added beside it."""
    section = lookahead_section(recell.bundle_timing(bundle), latency_table)
    return rewrite_section(bundle, LOOKAHEAD_HEADING, LIMITS_HEADING, section)


def update_real_voices(bundle: Path, corpus_dir: Path) -> Path:
    """Rewrites only the *Real voices* section of the bundle's card, from its speech evaluations: for a
    bundle evaluated again on real recordings after its run is gone."""
    corpus = json.loads((corpus_dir / "corpus.json").read_text())
    return rewrite_section(bundle, REAL_VOICES_HEADING, LOOKAHEAD_HEADING, speech_section(bundle, corpus))


def write_card(bundle: Path, corpus_dir: Path, run: Path | None, latency_table: Path | None = None) -> Path:
    description = json.loads((bundle / "bundle.json").read_text())
    timing = recell.bundle_timing(bundle)
    metrics = json.loads((bundle / "metrics.json").read_text())
    corpus = json.loads((corpus_dir / "corpus.json").read_text())
    provenance = description["provenance"]
    config = provenance["config"]
    if run is not None and (run / "loss.png").is_file():
        shutil.copyfile(run / "loss.png", bundle / "loss.png")
    minutes = provenance["training_seconds"] / 60
    past, future = description["window"]["past"], description["window"]["future"]
    kept = len(description["pose"]["kept_channels"])
    text = f"""# Model card: `{description["name"]}`

**Trained on synthetic data only.** The GENEA 2022 data that ReCell was designed for is licence-gated and
cannot be reached from where this model was made, so it learnt from a corpus that recell generates itself
(`python -m recell_train.synth`, see training/README.md): speech from offline TTS engines (espeak-ng, flite,
festival) and procedural conversational motion driven by that speech. It gestures like that generator, not
like a person captured in a studio. For a model of real motion, train the same pipeline on the GENEA 2022
folders (training/README.md).

## Data
{corpus_section(corpus)}
- Motion: GENEA 2022 skeleton (83 joints, 30 fps), generated from the speech it goes with: a gesture unit per
  phrase (preparation, beat strokes on the loudness peaks of the syllables, hold, retraction at the pause);
  hands, gesture space and hand shape follow how loud the phrase is spoken, and the arm follows the loudness
  between strokes; head nods on the syllable peaks and tilts per phrase; torso lean, weight shift, breathing;
  relaxed rest pose and listener nods while the partner talks. Random draws are per clip (the speaker's
  habits: preferred hand, amplitude, rest pose), never per phrase.

## Model
ReCell as in the paper (§3.2–3.4): highway frame encoder (3 × 150), bidirectional GRU (150) read at the window
centre over {past + 1 + future} frames ({past} past, {future} future), previous-output highway, fused to the
{description["latent_size"]}-d latent of a windowed auto-encoder over 3 poses ({kept} kept pose channels,
{len(description["pose"]["channels"]) - kept} constant ones re-inserted).
Input per frame: 26 MFCC, {description["input"]["text_columns"][1] - description["input"]["text_columns"][0]}
one-hot text columns and a transcript flag; {int(config["no_transcript_share"] * 100)} % of the training
sub-sequences had the text and the flag zeroed, so the model also gestures from audio alone.
{reading_line(config)}{level_line(description["audio"])}

## Training
- Auto-encoder: {config["ae_epochs"]} epochs, batch {config["ae_batch"]}; ReCell: {config["recell_epochs"]}
  epochs of {config["sequences_per_epoch"] or "all"} sub-sequences of {config["sequence"]} frames (stride
  {config["stride"]}), batch {config["recell_batch"]}; {schedule(config)}; loss MSE +
  {loss_terms(config)}; Adam, learning rate {config["learning_rate"]};
  seed {config["seed"]}.
- Took {minutes:.0f} min on {provenance["machine"]} (torch {provenance["torch"]}, CPU only).
- {selection_line(provenance)}
- Loss curves: `loss.png` beside this card.

![loss curves](loss.png)

Generated for held-out clip val_synth_0000 with its transcript, 20–24 s (`generated-val.png`, made with
`python -m recell_train.render`):

![generated motion](generated-val.png)

## Objective metrics
On the {metrics["clips"]} held-out synthetic clips (val/), against their ground truth, computed by
`python -m recell_train.evaluate` (definitions in its module documentation):

{metrics_table(metrics, VALIDATION_MODES)}

Coupling is the correlation of hand speed with the loudness envelope of the audio (the mix, partner included),
at the best lag within ±0.5 s; the gain over the same with the audio shifted by 5 s or more is what says the
motion follows its own speech.

{quality_remark(metrics)}

{REAL_VOICES_HEADING}{speech_section(bundle, corpus)}

{LOOKAHEAD_HEADING}{lookahead_section(timing, latency_table)}

{LIMITS_HEADING}- Synthetic voices and procedural motion only: expect the generator's gesture repertoire, not human
  variety.
- English text features (characters seen in the synthetic transcripts); other characters become UNK.
- Poses trail the speech by {timing["latency_frames"]} frames (*Lookahead and latency*); send the audio
  ahead of playback where it is known in advance (TTS), or choose a model that looks less far ahead.
"""
    path = bundle / "MODEL_CARD.md"
    path.write_text(text)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m recell_train.card", description=__doc__)
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--corpus", type=Path, help="the synthetic corpus (its corpus.json)")
    parser.add_argument("--run", type=Path, help="the training run, for its loss curves")
    parser.add_argument("--latency-table", type=Path, help="the table of python -m recell_train.latency")
    only = parser.add_mutually_exclusive_group()
    only.add_argument(
        "--only-latency",
        action="store_true",
        help="rewrite only the card's *Lookahead and latency* section with --latency-table (no corpus needed)",
    )
    only.add_argument(
        "--only-real-voices",
        action="store_true",
        help="rewrite only the card's *Real voices* section from the bundle's speech evaluations (needs --corpus)",
    )
    args = parser.parse_args(argv)
    if args.only_latency:
        if args.latency_table is None:
            parser.error("--only-latency needs --latency-table")
        print(update_lookahead(args.bundle, args.latency_table))
    elif args.corpus is None:
        parser.error("--corpus is needed to write a whole card or its real voices (or give --only-latency)")
    elif args.only_real_voices:
        print(update_real_voices(args.bundle, args.corpus))
    else:
        print(write_card(args.bundle, args.corpus, args.run, args.latency_table))


if __name__ == "__main__":
    main()
