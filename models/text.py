"""Instruction embedding that needs no download: hashed word and character n-grams.

An instruction is lower-cased and split into words; common function words are
dropped. Its features are the words, the word bigrams and the character
trigrams of every word (with boundary marks, so "pressing" stays close to
"press"). Each feature is hashed with BLAKE2b (stable across processes, unlike
Python's ``hash``) to an index and a sign in a ``dim``-long vector; the sum is
l2-normalised. The embedding is a function of the text itself, not a per-task
lookup, so a reworded instruction lands near the original.
"""

from __future__ import annotations

import hashlib
import re

import numpy as np

STOPWORDS = frozenset(
    "a an the it its to of on in into onto at from with by and or then is are be this that "
    "please robot".split())

WORD_WEIGHT = 1.0
BIGRAM_WEIGHT = 0.5
TRIGRAM_WEIGHT = 1.0  # shared by all trigrams of a word

# A small packaged lexicon of manipulation verbs and spellings mapped to one form,
# so that common rewordings share their word features.
CANONICAL = {
    "shut": "close", "closed": "close", "closing": "close", "opened": "open", "opening": "open",
    "grab": "pick", "grasp": "pick", "take": "pick", "lift": "pick", "put": "place", "set": "place",
    "drop": "place", "turn": "rotate", "twist": "rotate", "spin": "rotate", "shove": "push",
    "nudge": "push", "pressing": "press", "hit": "press", "tug": "pull", "drag": "pull",
    "target": "goal", "towards": "toward", "counterclockwise": "counter clockwise",
    "anticlockwise": "counter clockwise", "cw": "clockwise", "ccw": "counter clockwise",
}


def words(text: str) -> list[str]:
    """Content words of ``text`` (lower case, alphanumeric, canonical, stopwords removed)."""
    raw = re.findall(r"[a-z0-9]+", text.lower())
    out: list[str] = []
    for w in raw:
        if w not in CANONICAL and len(w) > 5 and w.endswith("ing"):
            w = w[:-3]  # pushing -> push, rotating -> rotat (its trigrams stay close)
        out += CANONICAL.get(w, w).split()
    return [w for w in out if w not in STOPWORDS]


def _slot(feature: str, dim: int) -> tuple[int, float]:
    digest = hashlib.blake2b(feature.encode(), digest_size=8).digest()
    value = int.from_bytes(digest, "little")
    return value % dim, 1.0 if (value >> 63) & 1 else -1.0


def features(text: str) -> dict[str, float]:
    """Weighted n-gram features of an instruction."""
    ws = words(text)
    out: dict[str, float] = {}

    def add(name: str, weight: float) -> None:
        out[name] = out.get(name, 0.0) + weight

    for w in ws:
        add("w:" + w, WORD_WEIGHT)
        marked = f"<{w}>"
        grams = [marked[i:i + 3] for i in range(len(marked) - 2)]
        for g in grams:
            add("c:" + g, TRIGRAM_WEIGHT / len(grams))
    for a, b in zip(ws, ws[1:], strict=False):
        add(f"b:{a} {b}", BIGRAM_WEIGHT)
    return out


def embed_text(text: str, dim: int = 512) -> np.ndarray:
    """The l2-normalised hashed embedding [dim] float32 of one instruction."""
    vec = np.zeros(dim, dtype=np.float64)
    for name, weight in features(text).items():
        index, sign = _slot(name, dim)
        vec[index] += sign * weight
    norm = np.linalg.norm(vec)
    return (vec / norm if norm > 0 else vec).astype(np.float32)


def embed_texts(texts: list[str], dim: int = 512) -> np.ndarray:
    """Embeddings [len(texts), dim] float32."""
    return np.stack([embed_text(t, dim) for t in texts]) if texts else np.zeros((0, dim), np.float32)


def fingerprint(dim: int) -> dict[str, object]:
    """What makes the embedding what it is (stored with checkpoints)."""
    return {"kind": "hashed_ngrams_blake2b", "dim": int(dim), "stopwords": sorted(STOPWORDS),
            "canonical": dict(sorted(CANONICAL.items())),
            "weights": [WORD_WEIGHT, BIGRAM_WEIGHT, TRIGRAM_WEIGHT]}
