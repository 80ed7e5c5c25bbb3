"""python -m recell_train.card --bundle DIR --corpus CORPUS: write the bundle's
MODEL_CARD.md from what the bundle and its corpus record (bundle.json,
metrics.json from recell_train.evaluate, corpus.json from the generator) and
copy the run's loss curves beside it."""

from __future__ import annotations

import argparse
import json
import shutil
from collections import Counter
from pathlib import Path

METRIC_ROWS = [
    ("acceleration_cm_s2", "average acceleration, upper body (cm/s²)"),
    ("jerk_cm_s3", "average jerk, upper body (cm/s³)"),
    ("wrist_speed_mean_cm_s", "mean wrist speed (cm/s)"),
    ("hellinger_wrist_speed_vs_natural", "Hellinger distance of wrist-speed histograms to natural (0 best)"),
    ("beat_consistency", "beat consistency with audio onsets (σ 0.1 s)"),
    ("coupling_matched", "speech–motion coupling, own audio"),
    ("coupling_mismatched", "speech–motion coupling, another clip's audio"),
]


def corpus_section(corpus: dict) -> str:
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
        f"- {partner} clips hold partner speech (another voice, 4–14 dB quieter, not in the transcript; the target "
        f"speaker listens); {noisy} have background noise (white, pink or brown, SNR 15–40 dB); {limited} are "
        "band-limited to 8 kHz; every sentence has its own level (−6 to +3 dB).\n"
    )


def metrics_table(metrics: dict) -> str:
    modes = [
        ("natural", "ground truth"),
        ("with_transcript", "model, with transcript"),
        ("audio_only", "model, audio only"),
    ]
    lines = ["| metric | " + " | ".join(label for _, label in modes) + " |", "|---" * (len(modes) + 1) + "|"]
    for key, label in METRIC_ROWS:
        lines.append(f"| {label} | " + " | ".join(str(metrics[mode][key]) for mode, _ in modes) + " |")
    return "\n".join(lines)


def quality_remark(metrics: dict) -> str:
    """A plain sentence on how much the model moves compared with the ground truth."""
    ratio = metrics["with_transcript"]["wrist_speed_mean_cm_s"] / metrics["natural"]["wrist_speed_mean_cm_s"]
    remark = f"The model's wrists move at {ratio:.0%} of the ground truth's mean speed"
    if ratio < 0.5:
        return (
            remark + ": it stays close to the mean pose and gestures far less than its training data (the "
            "regression to the mean of a model trained with a mean-squared loss, and a short CPU training run). "
            "Treat this bundle as a working default for the plumbing, not as a good gesture model."
        )
    return remark + "."


def write_card(bundle: Path, corpus_dir: Path, run: Path | None) -> Path:
    description = json.loads((bundle / "bundle.json").read_text())
    metrics = json.loads((bundle / "metrics.json").read_text())
    corpus = json.loads((corpus_dir / "corpus.json").read_text())
    provenance = description["provenance"]
    config = provenance["config"]
    if run is not None and (run / "loss.png").is_file():
        shutil.copyfile(run / "loss.png", bundle / "loss.png")
    minutes = provenance["training_seconds"] / 60
    text = f"""# Model card: `{description["name"]}`

**Trained on synthetic data only.** The GENEA 2022 data that ReCell was designed for is licence-gated and
cannot be reached from where this model was made, so it learnt from a corpus that recell generates itself
(`python -m recell_train.synth`, see training/README.md): speech from offline TTS engines (espeak-ng, flite,
festival) and procedural conversational motion driven by that speech. It gestures like that generator, not
like a person captured in a studio. For a model of real motion, train the same pipeline on the GENEA 2022
folders (training/README.md).

## Data
{corpus_section(corpus)}
- Motion: GENEA 2022 skeleton (83 joints, 30 fps); beat gestures with preparation, stroke and retraction timed
  to word onsets, one- and two-handed, four hand shapes, amplitude following loudness; head nods and tilts;
  torso lean, weight shift, breathing; relaxed rest pose and listener nods while the partner talks.

## Model
ReCell as in the paper (§3.2–3.4): highway frame encoder (3 × 150), bidirectional GRU (150) read at the window
centre over 61 frames (30 past, 30 future), previous-output highway, fused to the {description["latent_size"]}-d
latent of a windowed auto-encoder over 3 poses ({len(description["pose"]["kept_channels"])} kept pose channels,
{len(description["pose"]["channels"]) - len(description["pose"]["kept_channels"])} constant ones re-inserted).
Input per frame: 26 MFCC, {description["input"]["text_columns"][1] - description["input"]["text_columns"][0]}
one-hot text columns and a transcript flag; {int(config["no_transcript_share"] * 100)} % of the training
sub-sequences had the text and the flag zeroed, so the model also gestures from audio alone.

## Training
- Auto-encoder: {config["ae_epochs"]} epochs, batch {config["ae_batch"]}; ReCell: {config["recell_epochs"]}
  epochs of {config["sequences_per_epoch"] or "all"} sub-sequences of {config["sequence"]} frames (stride
  {config["stride"]}), batch {config["recell_batch"]}; zeroing schedule for the first {config["zeroing_epochs"]}
  epochs, then teacher forcing with p = {config["feedback_probability"]}; loss MSE +
  {config["difference_loss_weight"]} × MSE of frame differences; Adam, learning rate {config["learning_rate"]};
  seed {config["seed"]}.
- Took {minutes:.0f} min on {provenance["machine"]} (torch {provenance["torch"]}, CPU only).
- Loss curves: `loss.png` beside this card.

![loss curves](loss.png)

Generated for held-out clip val_synth_0000 with its transcript, 20–24 s (`generated-val.png`, made with
`python -m recell_train.render`):

![generated motion](generated-val.png)

## Objective metrics
On the {metrics["clips"]} held-out synthetic clips (val/), against their ground truth, computed by
`python -m recell_train.evaluate` (definitions in its module documentation):

{metrics_table(metrics)}

Coupling is the correlation of wrist speed with the loudness of the audio (the mix, partner included); the
matched–mismatched gap is what says the motion follows its own speech.

{quality_remark(metrics)}

## Limits
- Synthetic voices and procedural motion only: expect the generator's gesture repertoire, not human variety.
- English text features (characters seen in the synthetic transcripts); other characters become UNK.
- 1 s of lookahead: poses trail the speech by the window's 30 future frames plus smoothing.
"""
    path = bundle / "MODEL_CARD.md"
    path.write_text(text)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m recell_train.card", description=__doc__)
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--corpus", type=Path, required=True, help="the synthetic corpus (its corpus.json)")
    parser.add_argument("--run", type=Path, help="the training run, for its loss curves")
    args = parser.parse_args(argv)
    print(write_card(args.bundle, args.corpus, args.run))


if __name__ == "__main__":
    main()
