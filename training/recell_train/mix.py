"""python -m recell_train.mix --out DIR CORPUS CORPUS...: several synthetic
corpora as one, for training on all of them (`train --data DIR`).

DIR gets the GENEA layout (trn/ and val/, each with wav/, tsv/ and bvh/) filled
with symbolic links to the corpora's files, so nothing is copied: the first
corpus's clips keep their names, those of each later one are prefixed with
its folder's name (corpus folder `v7`: `v7_trn_synth_0000`), so the names say
where a clip came from and no two collide. DIR/corpus.json holds each
corpus's own corpus.json under `parts`, with the totals over all of them, the
real recordings any of them speaks and the clip list under the new names,
which the model card describes part by part (`recell_train.card`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from recell_train.synth.writer import KINDS, SPLITS


class MixError(ValueError):
    pass


def prefixes(corpora: list[Path]) -> list[str]:
    """The name prefix of each corpus's clips: none for the first, the folder's name for the others."""
    names = [Path(os.path.abspath(folder)).name for folder in corpora[1:]]
    for name in names:
        if names.count(name) > 1:
            raise MixError(f"two corpora are folders named {name!r}: their clips' names would collide")
    return ["", *(f"{name}_" for name in names)]


def read_corpus(folder: Path) -> dict:
    """The corpus's corpus.json, once its layout is checked (before anything is linked)."""
    path = folder / "corpus.json"
    if not path.is_file():
        raise MixError(f"{folder}: no corpus.json (a folder written by `python -m recell_train.synth`)")
    for split in SPLITS:
        for kind in KINDS:
            if not (folder / split / kind).is_dir():
                raise MixError(f"{folder}: no {split}/{kind}/ folder")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise MixError(f"{path}: {error}") from error


def link_clips(folder: Path, out: Path, tag: str) -> None:
    """Links every clip file of `folder` into `out` under its tagged name."""
    for split in SPLITS:
        for kind in KINDS:
            target_dir = out / split / kind
            target_dir.mkdir(parents=True, exist_ok=True)
            for source in sorted((folder / split / kind).glob(f"*.{kind}")):
                (target_dir / f"{tag}{source.name}").symlink_to(source.resolve())


def mix(corpora: list[Path], out: Path) -> dict:
    """Writes the mixed corpus into `out` (which must be new or empty) and returns its corpus.json."""
    if len(corpora) < 2:
        raise MixError("give at least two corpora to mix")
    if out.exists() and any(out.iterdir()):
        raise MixError(f"{out}: exists and is not empty")
    tags = prefixes(corpora)
    parts = [read_corpus(folder) for folder in corpora]
    clip_list = []
    for folder, part, tag in zip(corpora, parts, tags, strict=True):
        link_clips(folder, out, tag)
        clip_list += [{**clip, "name": tag + clip["name"]} for clip in part["clip_list"]]
    summary = {
        "parts": [{"path": str(folder.resolve()), **part} for folder, part in zip(corpora, parts, strict=True)],
        "clips": len(clip_list),
        "hours": round(sum(part["hours"] for part in parts), 3),
        "real_recordings": sorted({name for part in parts for name in part.get("real_recordings", [])}),
        "clip_list": clip_list,
    }
    (out / "corpus.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.mix", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True, help="the mixed corpus folder to create")
    parser.add_argument("corpora", type=Path, nargs="+", help="synthetic corpus folders (recell_train.synth)")
    args = parser.parse_args(argv)
    try:
        summary = mix(args.corpora, args.out)
    except (MixError, OSError) as error:
        sys.exit(f"error: {error}")
    print(f"{args.out}: {summary['clips']} clips, {summary['hours']} h, from {len(summary['parts'])} corpora")


if __name__ == "__main__":
    main()
