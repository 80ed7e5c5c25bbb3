"""Offline speech synthesis with exact word timings.

Three engines, each asked for the timing of every word it speaks:

- espeak-ng through its C library (ctypes): word and phoneme events carry
  audio positions; a word runs from its first phoneme to the next event.
- flite through its C library (ctypes): the utterance's Word relation gives
  each word's first and last segment.
- festival in batch mode: a Scheme script prints each word's start and end.
"""

from __future__ import annotations

import ctypes
import subprocess
import tempfile
from ctypes import CFUNCTYPE, POINTER, Structure, Union, c_char, c_char_p, c_float, c_int, c_short, c_uint, c_void_p
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile


@dataclass(frozen=True)
class Word:
    text: str
    start: float
    end: float


@dataclass
class Utterance:
    samples: np.ndarray  # float32 mono in [-1, 1]
    sample_rate: int
    words: list[Word]

    @property
    def duration(self) -> float:
        return len(self.samples) / self.sample_rate


@dataclass(frozen=True)
class Voice:
    """An engine, one of its voices, and how to speak."""

    engine: str  # "espeak", "flite" or "festival"
    name: str
    rate: float = 1.0  # speed factor, 1 = the voice's default
    pitch: float = 1.0  # pitch factor where the engine supports it

    def label(self) -> str:
        return f"{self.engine}:{self.name} rate {self.rate:.2f} pitch {self.pitch:.2f}"


ESPEAK_VOICES = [
    f"{base}+{variant}"
    for base in ["en-us", "en", "en-gb-scotland", "en-gb-x-rp", "en-029", "en-us-nyc"]
    for variant in ["m1", "m2", "m3", "m4", "m7", "f1", "f2", "f3", "f4", "f5", "klatt", "klatt4", "Andy", "annie"]
]
FLITE_VOICES = ["kal", "kal16", "awb", "rms", "slt"]
FESTIVAL_VOICES = ["kal_diphone", "ked_diphone", "cmu_us_slt_arctic_hts"]


class _EventId(Union):
    _fields_ = [("number", c_int), ("name", c_char_p), ("string", c_char * 8)]


class _EspeakEvent(Structure):
    _fields_ = [
        ("type", c_int),
        ("unique_identifier", c_uint),
        ("text_position", c_int),
        ("length", c_int),
        ("audio_position", c_int),
        ("sample", c_int),
        ("user_data", c_void_p),
        ("id", _EventId),
    ]


_ESPEAK_CALLBACK = CFUNCTYPE(c_int, POINTER(c_short), c_int, POINTER(_EspeakEvent))
_ESPEAK_WORD, _ESPEAK_PHONEME, _ESPEAK_LIST_TERMINATED = 1, 7, 0
_ESPEAK_RATE, _ESPEAK_PITCH = 1, 3
_ESPEAK_DEFAULT_RATE, _ESPEAK_DEFAULT_PITCH = 175, 50


class Espeak:
    """espeak-ng through libespeak-ng, synchronous, with phoneme events."""

    def __init__(self) -> None:
        self.lib = ctypes.CDLL("libespeak-ng.so.1")
        synchronous, with_phoneme_events = 2, 1
        self.sample_rate = self.lib.espeak_Initialize(synchronous, 200, None, with_phoneme_events)
        if self.sample_rate <= 0:
            raise RuntimeError("espeak-ng failed to initialise")
        self._samples: list[np.ndarray] = []
        self._events: list[tuple[int, int, int, bytes]] = []
        self._callback = _ESPEAK_CALLBACK(self._on_audio)  # kept alive: espeak holds the pointer
        self.lib.espeak_SetSynthCallback(self._callback)

    def _on_audio(self, wav, count, events) -> int:
        if count > 0:
            self._samples.append(np.ctypeslib.as_array(wav, shape=(count,)).copy())
        i = 0
        while events[i].type != _ESPEAK_LIST_TERMINATED:
            e = events[i]
            if e.type in (_ESPEAK_WORD, _ESPEAK_PHONEME):
                self._events.append((e.type, e.text_position, e.audio_position, bytes(e.id.string)))
            i += 1
        return 0

    def speak(self, text: str, voice: Voice) -> Utterance:
        self._samples, self._events = [], []
        if self.lib.espeak_SetVoiceByName(voice.name.encode()) != 0:
            raise ValueError(f"espeak-ng has no voice {voice.name!r}")
        self.lib.espeak_SetParameter(_ESPEAK_RATE, int(_ESPEAK_DEFAULT_RATE * voice.rate), 0)
        self.lib.espeak_SetParameter(_ESPEAK_PITCH, int(np.clip(_ESPEAK_DEFAULT_PITCH * voice.pitch, 0, 99)), 0)
        data = text.encode()
        characters_utf8 = 1
        self.lib.espeak_Synth(data, len(data) + 1, 0, 0, 0, characters_utf8, None, None)
        self.lib.espeak_Synchronize()
        samples = np.concatenate(self._samples) if self._samples else np.zeros(0, np.int16)
        duration = len(samples) / self.sample_rate
        return Utterance(samples.astype(np.float32) / 32768.0, self.sample_rate, self._words(text, duration))

    def _words(self, text: str, duration: float) -> list[Word]:
        """A word runs from its first phoneme to the event after its last."""
        words: list[Word] = []
        events = self._events
        for i, (kind, position, _, _) in enumerate(events):
            if kind != _ESPEAK_WORD:
                continue
            phonemes = []
            j = i + 1
            while j < len(events) and events[j][0] != _ESPEAK_WORD:
                if events[j][0] == _ESPEAK_PHONEME and not events[j][3].startswith(b"_"):
                    phonemes.append(j)
                j += 1
            if not phonemes:
                continue
            start = events[phonemes[0]][2] / 1000.0
            after_last = phonemes[-1] + 1
            end = events[after_last][2] / 1000.0 if after_last < len(events) else duration
            word = _word_at(text, position - 1)
            if word:
                words.append(Word(word, start, max(end, start)))
        return words


def _word_at(text: str, index: int) -> str:
    """The word of `text` that starts at character `index`, without punctuation."""
    rest = text[index:].split(maxsplit=1)
    return rest[0].strip('.,;:!?"()') if rest else ""


class _FliteWave(Structure):
    _fields_ = [
        ("type", c_char_p),
        ("sample_rate", c_int),
        ("num_samples", c_int),
        ("num_channels", c_int),
        ("samples", POINTER(c_short)),
    ]


class _FliteVoice(Structure):
    _fields_ = [("name", c_char_p), ("features", c_void_p), ("ffunctions", c_void_p)]


class Flite:
    """flite through libflite, reading word timings off the utterance."""

    def __init__(self) -> None:
        self.lib = ctypes.CDLL("libflite.so.1", mode=ctypes.RTLD_GLOBAL)
        for support in ["libflite_usenglish.so.1", "libflite_cmulex.so.1"]:
            ctypes.CDLL(support, mode=ctypes.RTLD_GLOBAL)
        lib = self.lib
        lib.flite_init()
        for name, restype, argtypes in [
            ("flite_synth_text", c_void_p, [c_char_p, c_void_p]),
            ("utt_relation", c_void_p, [c_void_p, c_char_p]),
            ("relation_head", c_void_p, [c_void_p]),
            ("item_next", c_void_p, [c_void_p]),
            ("ffeature_float", c_float, [c_void_p, c_char_p]),
            ("ffeature_string", c_char_p, [c_void_p, c_char_p]),
            ("utt_wave", POINTER(_FliteWave), [c_void_p]),
            ("delete_utterance", None, [c_void_p]),
            ("flite_feat_set_float", None, [c_void_p, c_char_p, c_float]),
        ]:
            getattr(lib, name).restype = restype
            getattr(lib, name).argtypes = argtypes
        self._voices: dict[str, tuple[ctypes.CDLL, int]] = {}

    def _voice(self, name: str) -> int:
        if name not in self._voices:
            library = ctypes.CDLL(f"libflite_cmu_us_{name}.so.1")
            register = getattr(library, f"register_cmu_us_{name}")
            register.restype, register.argtypes = c_void_p, [c_char_p]
            self._voices[name] = (library, register(None))
        return self._voices[name][1]

    def speak(self, text: str, voice: Voice) -> Utterance:
        handle = self._voice(voice.name)
        features = ctypes.cast(handle, POINTER(_FliteVoice)).contents.features
        self.lib.flite_feat_set_float(features, b"duration_stretch", 1.0 / voice.rate)
        self.lib.flite_feat_set_float(features, b"int_f0_target_mean", 100.0 * voice.pitch)
        utt = self.lib.flite_synth_text(text.encode(), handle)
        try:
            wave = self.lib.utt_wave(utt).contents
            samples = np.ctypeslib.as_array(wave.samples, shape=(wave.num_samples * wave.num_channels,))
            samples = samples.reshape(-1, wave.num_channels).mean(axis=1).astype(np.float32) / 32768.0
            words = []
            item = self.lib.relation_head(self.lib.utt_relation(utt, b"Word"))
            while item:
                name = self.lib.ffeature_string(item, b"name").decode()
                start = self.lib.ffeature_float(item, b"R:SylStructure.daughter1.daughter1.R:Segment.p.end")
                end = self.lib.ffeature_float(item, b"R:SylStructure.daughtern.daughtern.R:Segment.end")
                words.append(Word(name, float(start), float(end)))
                item = self.lib.item_next(item)
            return Utterance(samples, wave.sample_rate, words)
        finally:
            self.lib.delete_utterance(utt)


_FESTIVAL_SCRIPT = """
(voice_{voice})
(Parameter.set 'Duration_Stretch {stretch})
(set! utt (Utterance Text "{text}"))
(utt.synth utt)
(utt.save.wave utt "{wav}" 'riff)
(mapcar (lambda (w)
  (format t "%s\\t%s\\t%s\\n" (item.name w)
    (item.feat w "R:SylStructure.daughter1.daughter1.segment_start")
    (item.feat w "word_end")))
  (utt.relation.items utt 'Word))
"""


class Festival:
    """festival in batch mode, one process per utterance."""

    def speak(self, text: str, voice: Voice) -> Utterance:
        with tempfile.TemporaryDirectory() as scratch:
            wav = Path(scratch) / "utt.wav"
            script = _FESTIVAL_SCRIPT.format(
                voice=voice.name, stretch=1.0 / voice.rate, text=text.replace('"', ""), wav=wav
            )
            script_path = Path(scratch) / "speak.scm"
            script_path.write_text(script)
            result = subprocess.run(
                ["festival", "--batch", str(script_path)], capture_output=True, text=True, check=True, timeout=120
            )
            samples, rate = soundfile.read(wav, dtype="float32", always_2d=True)
        words = []
        for line in result.stdout.splitlines():
            fields = line.split("\t")
            if len(fields) == 3:
                words.append(Word(fields[0], float(fields[1]), float(fields[2])))
        return Utterance(samples.mean(axis=1), rate, words)


class Synthesizer:
    """All engines behind one call; each is started on first use."""

    def __init__(self) -> None:
        self._engines: dict[str, Espeak | Flite | Festival] = {}

    def speak(self, text: str, voice: Voice) -> Utterance:
        if voice.engine not in self._engines:
            self._engines[voice.engine] = {"espeak": Espeak, "flite": Flite, "festival": Festival}[voice.engine]()
        utterance = self._engines[voice.engine].speak(text, voice)
        if not utterance.words or utterance.duration == 0:
            raise RuntimeError(f"{voice.label()} produced no speech for {text!r}")
        return utterance
