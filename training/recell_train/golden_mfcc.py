"""Write the librosa reference MFCC that the Rust tests compare against.

For each recording the speech is resampled to 24 kHz by librosa (soxr), saved
as a 32-bit float WAV (so the Rust side can also be checked without any
resampling of its own), and its MFCC is computed with librosa using the
parameters of recell's default feature configuration:

    centred frames, Hann window, n_fft 1600, hop 800, power 2, 64 Slaney mel
    bands over 0-8000 Hz (Slaney area normalisation), 10*log10 with a floor of
    1e-10 and no top_db clipping, DCT-II (ortho), 26 coefficients.

Run from the project root:

    training/.venv/bin/python -m recell_train.golden_mfcc tests/data/speech/bobby.wav \
        tests/data/speech/mary.wav --out tests/data/librosa
"""

import argparse
import json
from pathlib import Path

import librosa
import numpy as np
import soundfile

SAMPLE_RATE = 24000
PARAMS = {
    "n_fft": 1600,
    "hop_length": 800,
    "n_mels": 64,
    "fmin": 0.0,
    "fmax": 8000.0,
    "n_mfcc": 26,
    "amin": 1e-10,
}


def reference_mfcc(samples: np.ndarray) -> np.ndarray:
    """MFCC of 24 kHz mono samples, shape (frames, 26), librosa's frames."""
    mel_power = librosa.feature.melspectrogram(
        y=samples,
        sr=SAMPLE_RATE,
        n_fft=PARAMS["n_fft"],
        hop_length=PARAMS["hop_length"],
        window="hann",
        center=True,
        pad_mode="constant",
        power=2.0,
        n_mels=PARAMS["n_mels"],
        fmin=PARAMS["fmin"],
        fmax=PARAMS["fmax"],
        htk=False,
        norm="slaney",
    )
    log_mel = librosa.power_to_db(mel_power, ref=1.0, amin=PARAMS["amin"], top_db=None)
    mfcc = librosa.feature.mfcc(S=log_mel, n_mfcc=PARAMS["n_mfcc"], dct_type=2, norm="ortho")
    return np.ascontiguousarray(mfcc.T, dtype=np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("wavs", nargs="+", type=Path, help="speech recordings (any rate)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the golden files")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for wav in args.wavs:
        samples, rate = librosa.load(wav, sr=None, mono=True)
        resampled = librosa.resample(samples, orig_sr=rate, target_sr=SAMPLE_RATE, res_type="soxr_hq")
        resampled_path = wav.with_name(f"{wav.stem}_24k_f32.wav")
        soundfile.write(resampled_path, resampled, SAMPLE_RATE, subtype="FLOAT")
        mfcc = reference_mfcc(resampled)
        np.save(args.out / f"{wav.stem}_mfcc.npy", mfcc)
        print(f"{wav}: {len(samples)} samples at {rate} Hz -> {resampled_path}, MFCC {mfcc.shape}")
    provenance = {"librosa": librosa.__version__, "numpy": np.__version__, "sample_rate": SAMPLE_RATE, **PARAMS}
    (args.out / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")


if __name__ == "__main__":
    main()
