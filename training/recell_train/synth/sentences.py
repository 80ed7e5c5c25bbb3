"""Conversational English sentences of varied length and punctuation.

A small grammar over word banks: statements, questions, exclamations and
back-channel replies, with fillers, commas and clauses. No digits: engines
would speak "42" as two words and the transcript would no longer match.
"""

from __future__ import annotations

import numpy as np

FILLERS = ["well", "so", "you know", "I mean", "actually", "oh", "okay", "right", "honestly", "basically", "look"]
SUBJECTS = [
    "I",
    "we",
    "you",
    "they",
    "my brother",
    "my friend",
    "the teacher",
    "our neighbour",
    "everyone",
    "nobody",
    "my mother",
    "the kids",
    "that guy",
    "my boss",
    "the whole team",
    "she",
    "he",
    "people",
]
VERBS = [
    "went to",
    "talked about",
    "looked at",
    "forgot",
    "loved",
    "hated",
    "finished",
    "started",
    "visited",
    "bought",
    "found",
    "lost",
    "painted",
    "cooked",
    "watched",
    "remembered",
    "built",
    "fixed",
    "sold",
    "missed",
    "played with",
    "argued about",
    "thought about",
    "cleaned",
    "moved",
    "borrowed",
    "carried",
    "opened",
]
OBJECTS = [
    "the old house",
    "a new car",
    "the garden",
    "that movie",
    "the concert",
    "dinner",
    "the whole thing",
    "a big dog",
    "the kitchen",
    "my bike",
    "the beach",
    "a little shop",
    "the mountains",
    "the train station",
    "breakfast",
    "the football game",
    "a strange letter",
    "the library",
    "the office",
    "a birthday cake",
    "the market",
    "his guitar",
    "the photos",
    "the river",
    "some coffee",
    "the museum",
    "a jigsaw puzzle",
]
TIMES = [
    "yesterday",
    "last week",
    "this morning",
    "every summer",
    "on sunday",
    "a long time ago",
    "tonight",
    "after work",
    "before lunch",
    "last year",
    "all the time",
    "once in a while",
    "right away",
]
ADJECTIVES = [
    "amazing",
    "terrible",
    "boring",
    "wonderful",
    "strange",
    "funny",
    "beautiful",
    "exhausting",
    "fantastic",
    "weird",
    "lovely",
    "awful",
    "expensive",
    "quiet",
    "crazy",
    "perfect",
    "difficult",
]
CONNECTORS = ["and then", "but", "because", "so", "although", "and", "while", "until", "since", "whereas"]
QUESTION_STARTS = [
    "do you think",
    "have you ever",
    "did you know that",
    "would you",
    "can you imagine if",
    "why do",
    "how often do",
    "what if",
    "do you remember when",
    "isn't it true that",
]
REPLIES = [
    "yeah",
    "right",
    "exactly",
    "oh really",
    "no way",
    "I see",
    "sure",
    "hmm",
    "of course",
    "totally",
    "that's true",
    "I know",
    "wow",
    "okay",
]
REASONS = [
    "it was raining",
    "we were tired",
    "nobody told us",
    "it was cheaper",
    "the shop was closed",
    "everyone was there",
    "it felt right",
    "we had time",
    "I couldn't sleep",
    "the weather was nice",
]


class SentenceMaker:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def _pick(self, bank: list[str]) -> str:
        return bank[self.rng.integers(len(bank))]

    def _clause(self) -> str:
        parts = [self._pick(SUBJECTS), self._pick(VERBS), self._pick(OBJECTS)]
        if self.rng.random() < 0.5:
            parts.append(self._pick(TIMES))
        return " ".join(parts)

    def statement(self) -> str:
        parts = []
        if self.rng.random() < 0.4:
            parts.append(self._pick(FILLERS) + ",")
        parts.append(self._clause())
        for _ in range(self.rng.integers(0, 3)):
            choice = self.rng.random()
            if choice < 0.4:
                parts.append(f"{self._pick(CONNECTORS)} {self._clause()}")
            elif choice < 0.7:
                parts.append(f"because {self._pick(REASONS)}")
            else:
                parts[-1] += ","
                parts.append(f"it was {self._pick(ADJECTIVES)}")
        return _finish(" ".join(parts), self._pick([".", ".", ".", "!"]))

    def question(self) -> str:
        start = self._pick(QUESTION_STARTS)
        return _finish(f"{start} {self._clause()}", "?")

    def reply(self) -> str:
        reply = self._pick(REPLIES)
        if self.rng.random() < 0.5:
            reply += f", it was {self._pick(ADJECTIVES)}"
        return _finish(reply, self._pick([".", "!", "?"]) if self.rng.random() < 0.3 else ".")

    def sentence(self) -> str:
        roll = self.rng.random()
        if roll < 0.65:
            return self.statement()
        if roll < 0.85:
            return self.question()
        return self.reply()


def _finish(text: str, mark: str) -> str:
    text = text.rstrip(",")
    return text[0].upper() + text[1:] + mark
