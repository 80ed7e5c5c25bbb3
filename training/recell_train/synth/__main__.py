"""python -m recell_train.synth: write a synthetic corpus in the GENEA 2022
layout (trn/ and val/, each with wav/, tsv/ and bvh/) plus corpus.json, which
records how every clip was made. Deterministic for a given --seed."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from recell_train import recell

from .corpus import ClipPlan
from .real import DEFAULT_REAL_SPEECH, training_recordings
from .writer import KINDS, SPLITS, init_worker, write_clip

DEFAULT_SKELETON = recell.PROJECT_ROOT.parent / "shared" / "reference" / "genea2022-skeleton.json"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m recell_train.synth", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="corpus folder to create")
    parser.add_argument(
        "--hours",
        type=float,
        default=6.5,
        help="approximate total audio, trn and val together (the default gives over 3 h of the speaker's words)",
    )
    parser.add_argument("--seed", type=int, default=2022)
    parser.add_argument("--val-fraction", type=float, default=0.1, help="share of clips in val/")
    parser.add_argument("--clip-seconds", type=float, nargs=2, default=(40.0, 80.0), metavar=("MIN", "MAX"))
    parser.add_argument("--jobs", type=int, default=2, help="worker processes")
    parser.add_argument("--skeleton", type=Path, default=DEFAULT_SKELETON, help="GENEA skeleton JSON")
    parser.add_argument(
        "--real-speech",
        type=Path,
        default=DEFAULT_REAL_SPEECH,
        help="folder of real recordings (WAV) that speak in --real-share of the training clips; "
        "recordings with a TextGrid beside them are left out, as the real-voice validation set",
    )
    parser.add_argument(
        "--real-share",
        type=float,
        default=0.0,
        help="share of training clips spoken by a real recording (default 0: TTS voices only, like the default model)",
    )
    parser.add_argument(
        "--speaker-dbfs",
        type=float,
        nargs=2,
        default=(-22.0, -16.0),
        metavar=("MIN", "MAX"),
        help="range of each clip's overall level: the speaker's RMS over their speech, in dBFS",
    )
    parser.add_argument(
        "--relative-level",
        action="store_true",
        help="gestures follow the speaker's level relative to their own median voiced level, not the absolute "
        "level (for models that hear the input through a level normaliser: train with normalise_level=true)",
    )
    parser.add_argument(
        "--noise-snr", type=float, nargs=2, default=(15.0, 40.0), metavar=("MIN", "MAX"), help="background noise, dB"
    )
    parser.add_argument(
        "--reverb-share", type=float, default=0.0, help="share of clips heard in a reverberant room (default 0)"
    )
    parser.add_argument(
        "--partner-share",
        type=float,
        default=0.5,
        help="share of clips with a conversation partner, heard 14-24 dB under the speaker while the speaker "
        "listens (default 0.5; 0: the speaker alone, as a client's own microphone hears it)",
    )
    parser.add_argument(
        "--loudness-contour",
        type=float,
        default=0.0,
        metavar="DB",
        help="a slow random gain on the speaker's voice, this many dB of standard deviation, which the motion "
        "follows, so that loudness varies in ways the TTS voices' rules do not (default 0: none)",
    )
    parser.add_argument(
        "--beat-scale",
        type=float,
        default=1.0,
        metavar="S",
        help="the size of every beat stroke relative to the generator's own (default 1; 1.3 moves the wrists "
        "at about 54 cm/s while the speaker talks, as natural conversational motion capture does, not 42)",
    )
    args = parser.parse_args(argv)
    if not args.skeleton.is_file():
        sys.exit(f"error: no skeleton at {args.skeleton} (give --skeleton)")
    if args.hours <= 0 or not 0 <= args.val_fraction < 1 or not 0 < args.clip_seconds[0] <= args.clip_seconds[1]:
        sys.exit("error: need --hours > 0, 0 <= --val-fraction < 1 and 0 < MIN <= MAX for --clip-seconds")
    shares = [
        ("--real-share", args.real_share),
        ("--reverb-share", args.reverb_share),
        ("--partner-share", args.partner_share),
    ]
    for flag, share in shares:
        if not 0 <= share <= 1:
            sys.exit(f"error: {flag} must be between 0 and 1, not {share}")
    for flag, (low, high) in [("--speaker-dbfs", args.speaker_dbfs), ("--noise-snr", args.noise_snr)]:
        if low > high:
            sys.exit(f"error: {flag} needs MIN <= MAX, not {low} {high}")
    if args.loudness_contour < 0:
        sys.exit(f"error: --loudness-contour must be 0 dB or more, not {args.loudness_contour}")
    if args.beat_scale <= 0:
        sys.exit(f"error: --beat-scale must be above 0, not {args.beat_scale}")
    if args.speaker_dbfs[1] > -3:
        sys.exit(f"error: --speaker-dbfs MAX {args.speaker_dbfs[1]} would clip: at most -3 dBFS")
    real_recordings = []
    if args.real_share > 0:
        try:
            real_recordings = [p.name for p in training_recordings(args.real_speech)]
        except FileNotFoundError as error:
            sys.exit(f"error: {error} (give --real-speech DIR, or --real-share 0 for TTS voices only)")
        if not real_recordings:
            sys.exit(f"error: {args.real_speech} has no WAV recording without a TextGrid beside it")

    clips = max(2, round(args.hours * 3600 / np.mean(args.clip_seconds)))
    val = max(1, round(clips * args.val_fraction)) if args.val_fraction > 0 else 0
    jobs = [(args.out, "trn", f"trn_synth_{i:04d}", args.seed, i) for i in range(clips - val)]
    jobs += [(args.out, "val", f"val_synth_{i:04d}", args.seed, i) for i in range(val)]
    for split in SPLITS if val else SPLITS[:1]:
        for kind in KINDS:
            (args.out / split / kind).mkdir(parents=True, exist_ok=True)
    recell.binary()  # fail before any work if the binary is missing

    plan = ClipPlan(
        clip_seconds=tuple(args.clip_seconds),
        speaker_dbfs=tuple(args.speaker_dbfs),
        relative_level=args.relative_level,
        noise_snr_db=tuple(args.noise_snr),
        reverb_share=args.reverb_share,
        partner_share=args.partner_share,
        real_share=args.real_share,
        real_speech=args.real_speech,
        loudness_contour_db=args.loudness_contour,
        beat_scale=args.beat_scale,
    )
    started = time.time()
    context = multiprocessing.get_context("spawn")
    with context.Pool(args.jobs, init_worker, (str(args.skeleton), plan)) as pool:
        records = list(tqdm(pool.imap(write_clip, jobs), total=len(jobs), unit="clip", desc="synth"))
    summary = {
        "seed": args.seed,
        "real_share": args.real_share,
        "real_recordings": real_recordings,
        "speaker_dbfs": list(args.speaker_dbfs),
        "relative_level": args.relative_level,
        "noise_snr_db": list(args.noise_snr),
        "reverb_share": args.reverb_share,
        "partner_share": args.partner_share,
        "loudness_contour_db": args.loudness_contour,
        "beat_scale": args.beat_scale,
        "clips": len(records),
        "hours": round(sum(r["seconds"] for r in records) / 3600, 3),
        "speaker_speech_hours": round(sum(r["speaker_speech_seconds"] for r in records) / 3600, 3),
        "partner_speech_hours": round(sum(r["partner_speech_seconds"] for r in records) / 3600, 3),
        "generation_seconds": round(time.time() - started, 1),
        "clip_list": records,
    }
    (args.out / "corpus.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(
        f"{summary['clips']} clips, {summary['hours']} h of audio ({summary['speaker_speech_hours']} h of the "
        f"speaker's words) in {args.out}, {summary['generation_seconds']} s",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
