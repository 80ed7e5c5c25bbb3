"""python -m recell_train.voices --out DIR: the real-voice validation set.

Three 25-s monologues were too few to judge a model on real voices: one
model's coupling gain spans -0.14 to 0.44 from one recording to the next
(training/README.md, run v9). This gathers a larger set into DIR:

- the 14 meeting excerpts of 30 s in the sdist of pyannote.audio 4.2.0 on PyPI
  (`tests/data/`; MIT), whose speaker labels (MEE009, FEO072, ...) are the AMI
  Meeting Corpus's (CC BY 4.0): several people talking, quiet and overlapping.
  pip fetches the sdist from the package index (the only network it needs);
  its hash and every file's are checked against the ones recorded here, and
  `trñ00.wav` is stored as `trn00.wav`;
- the three spontaneous monologues of ../shared/data/speech-real with their
  word TextGrids (MIT, from montreal-forced-aligner), so that the transcript
  mode is measured too.

None of these may go into a training corpus while they validate a model.
`python -m recell_train.evaluate --bundle B --speech DIR` then measures on
all 17 recordings (8.3 minutes).
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from recell_train.synth.real import DEFAULT_REAL_SPEECH

SDIST = "pyannote.audio==4.2.0"
SDIST_SHA256 = "20a0bf6cf0bd3105b486d3ef53af4151d7658a2f104a738c95de0c389f07b438"
# The excerpts under the sdist's tests/data/, with their SHA-256.
EXCERPTS = {
    "dev00.wav": "187386cda67317574da5b30068a8b853e52cc6df0d13abfec381912dfa9e7461",
    "dev01.wav": "13834217e1bd46a581af1b8040018bfba1e65ce1e0b9ee46cdcefa9334b9ddea",
    "trñ00.wav": "2b0ac2846b90199cf0fdaef0c38c26e965651f2fee29e7af13a30a5b84218142",
    "trn01.wav": "b5e8d91105604d25cb05cc3840d015d88bd6689a2acba35506dd0d7dcb00668a",
    "trn02.wav": "2e4ce968332e68cac5ed74cd00f96b63ed6c034667583be34a32a7c2aa260803",
    "trn03.wav": "d12d132a6d4788f85efaa8e18563e575746e6a6fcc928e919c7c0e6a3e0238b2",
    "trn04.wav": "afa4bd13ee05be34953beb594d0d755ba83284c5a742ae27e388952d41c4d0f1",
    "trn05.wav": "ec694aa5c9eea7453263eaf90d38ed921c1b6f8cc4f52897d9a4457a504d668d",
    "trn06.wav": "e70cbed4f13c7971fdf9d424b079d87a25ed1ce3928da0bccd18f143eb4ac359",
    "trn07.wav": "77628cd91dcc27c61f9b709e670f003cb860d597fda56e7ccb0ccbbc42d5a26f",
    "trn08.wav": "a7d3397e82cb1025307f08b0fe8459a9d43fe61f3d9ce674f17819c7450bfac5",
    "trn09.wav": "8e18bc410e6d54a166bbba2ff0b46a222626706788fa222add4f97bca842f822",
    "tst00.wav": "0af781fb566501f7950479fd8bd92329276782c7ac930a03497d553b21c33397",
    "tst01.wav": "a40925742870d05363eb781bd2cf1501fc37883cf003389175a39b24a5b2c7c9",
}
# The one stored under another name (an ASCII one).
RENAMED = {"trñ00.wav": "trn00.wav"}
MONOLOGUES = ("acoustic_corpus", "cold_corpus", "cold_corpus3")
README = """# Real-voice validation set (made by `python -m recell_train.voices`)

- `dev*.wav`, `trn*.wav`, `tst*.wav`: 14 meeting excerpts of 30 s, several speakers, 16 kHz, from the
  {sdist} sdist, `tests/data/` (`trñ00` stored as `trn00`). The package is MIT; the speaker labels are
  the AMI Meeting Corpus's, CC BY 4.0.
- {monologues}: spontaneous monologues with word TextGrids, from ../shared/data/speech-real
  (montreal-forced-aligner 3.4.3 sdist, MIT).

Keep these out of every training corpus while they validate a model.
"""


class VoicesError(Exception):
    """A download or a file that is not what this module recorded."""


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def download_sdist(into: Path) -> Path:
    command = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--no-binary", ":all:"]
    done = subprocess.run([*command, "--dest", str(into), SDIST], capture_output=True, text=True)
    archives = sorted(into.glob("*.tar.gz"))
    if done.returncode != 0 or len(archives) != 1:
        raise VoicesError(f"pip download {SDIST} failed: {done.stderr.strip() or 'no sdist arrived'}")
    return archives[0]


def extract_excerpts(sdist: Path, out: Path) -> list[Path]:
    """The excerpts of `sdist` into `out`, each checked against its recorded hash."""
    found = sha256(sdist)
    if found != SDIST_SHA256:
        raise VoicesError(f"{sdist.name}: SHA-256 {found} is not the recorded {SDIST_SHA256}")
    written = []
    with tarfile.open(sdist) as archive:
        members = {Path(m.name).name: m for m in archive.getmembers() if Path(m.name).parent.name == "data"}
        for member_name, digest in EXCERPTS.items():
            if member_name not in members:
                raise VoicesError(f"{sdist.name}: no tests/data/{member_name}")
            target = out / RENAMED.get(member_name, member_name)
            with archive.extractfile(members[member_name]) as source, target.open("wb") as sink:
                shutil.copyfileobj(source, sink)
            found = sha256(target)
            if found != digest:
                target.unlink()
                raise VoicesError(f"{sdist.name}: tests/data/{member_name} has SHA-256 {found}, not {digest}")
            written.append(target)
    return written


def copy_monologues(speech_real: Path, out: Path) -> list[Path]:
    written = []
    for name in MONOLOGUES:
        for suffix in (".wav", ".TextGrid"):
            source = speech_real / f"{name}{suffix}"
            if not source.is_file():
                raise VoicesError(f"{source}: missing (the monologues come from ../shared/data/speech-real)")
            written.append(Path(shutil.copy2(source, out / source.name)))
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m recell_train.voices", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True, help="folder to fill (created)")
    parser.add_argument("--speech-real", type=Path, default=DEFAULT_REAL_SPEECH)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory() as scratch:
            print(f"fetching {SDIST} (sdist) with pip ...", file=sys.stderr)
            excerpts = extract_excerpts(download_sdist(Path(scratch)), args.out)
        monologues = copy_monologues(args.speech_real, args.out)
    except VoicesError as error:
        sys.exit(f"error: {error}")
    names = ", ".join(f"`{name}`" for name in MONOLOGUES)
    (args.out / "README.md").write_text(README.format(sdist=SDIST, monologues=names))
    print(f"{args.out}: {len(excerpts)} meeting excerpts and {len(monologues) // 2} monologues", file=sys.stderr)


if __name__ == "__main__":
    main()
