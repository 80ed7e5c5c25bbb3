"""python -m recell_train.latency BUNDLE... [-o TABLE.md]: the latency table of issue 18, one row per
bundle: how far it looks ahead (its window's future frames, its smoothing's lookahead, the algorithmic
latency that follows, in frames and milliseconds, as `recell bundle-info` computes it) against what that
costs in motion, from the bundle's evaluations (metrics.json of `evaluate --data`, speech-metrics.json of
`evaluate --speech`, voices-metrics.json of the same on the set of `recell_train.voices`): wrist speed while the
speaker talks, jerk, coupling gain and the longest frozen stretch, with the transcript and audio only, on the
held-out synthetic clips and on the real recordings.
The same table goes into training/README.md and the model cards (`card --latency-table`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from recell_train import recell

COLUMNS = [
    ("wrist_speed_speaking_cm_s", "wrist speed while talking, cm/s"),
    ("jerk_cm_s3", "jerk, cm/s³"),
    ("coupling_gain", "coupling gain"),
    ("frozen_longest_s", "longest frozen stretch, s"),
]
# (evaluation file, what it was evaluated on, its modes: with the transcript and audio only, or audio only)
EVALUATIONS = [
    ("metrics.json", "held-out synthetic clips", ("with_transcript", "audio_only")),
    ("speech-metrics.json", "real recordings with words", ("with_transcript", "transcribed_audio_only")),
    ("voices-metrics.json", "the 17 recordings of `recell_train.voices`, audio only", ("audio_only",)),
]


def pair(values: dict, key: str, modes: tuple[str, str]) -> str:
    return " / ".join("–" if values[mode].get(key) is None else f"{values[mode][key]:g}" for mode in modes)


def row(bundle: Path, timing: dict) -> str:
    smoothing, frames = timing["smoothing"], timing["latency_frames"]
    cells = [
        str(timing["window"]["future"]),
        f"SG({smoothing['window']}, {smoothing['order']}), {smoothing['lookahead']} ahead",
        f"{frames} ({timing['latency_ms']:.0f} ms)",
    ]
    for file, _, modes in EVALUATIONS:
        path = bundle / file
        values = json.loads(path.read_text()) if path.is_file() else None
        cells += [pair(values, key, modes) if values else "not evaluated" for key, _ in COLUMNS]
    return f"| `{timing['name']}` | " + " | ".join(cells) + " |"


def truth_rows(bundles: list[Path], names: list[str]) -> list[str]:
    """The held-out clips' own motion, for scale: one row for each set of clips the bundles were evaluated
    on (bundles from different corpora have different held-out clips), naming its bundles when there are
    several."""
    clip_sets: dict[str, tuple[dict, list[str]]] = {}
    for bundle, name in zip(bundles, names, strict=True):
        path = bundle / "metrics.json"
        if path.is_file():
            natural = json.loads(path.read_text())["natural"]
            clip_sets.setdefault(json.dumps(natural, sort_keys=True), (natural, []))[1].append(name)
    rows = []
    for natural, names in clip_sets.values():
        label = "ground truth of the held-out clips"
        if len(clip_sets) > 1:
            label += " of " + ", ".join(f"`{name}`" for name in names)
        cells = ["–", "–", "–"] + ["–" if natural.get(key) is None else f"{natural[key]:g}" for key, _ in COLUMNS]
        cells += ["–"] * (len(COLUMNS) * (len(EVALUATIONS) - 1))
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    return rows


def table(bundles: list[Path]) -> str:
    header = ["bundle", "future frames F", "smoothing", "latency, frames"]
    for _, where, _ in EVALUATIONS:
        header += [f"{where}: {label}" for _, label in COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    timings = [recell.bundle_timing(bundle) for bundle in bundles]
    lines += [row(bundle, timing) for bundle, timing in zip(bundles, timings, strict=True)]
    lines += truth_rows(bundles, [timing["name"] for timing in timings])
    return "\n".join(lines) + "\n\nEach pair: with the transcript / audio only.\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m recell_train.latency", description=__doc__)
    parser.add_argument("bundles", type=Path, nargs="+")
    parser.add_argument("-o", "--out", type=Path, help="write the table here (else print it)")
    args = parser.parse_args(argv)
    text = table(args.bundles)
    if args.out:
        args.out.write_text(text)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
