"""Language perturbation: reworded, paraphrased and padded task instructions.

Three graded transformations, drawn once per episode from the perturbation's
generator (level-independent draws, so a higher level only adds change):

1. word substitution: each content word with a synonym entry is replaced with
   probability ``0.25 x level`` (all of them from level 4);
2. from level 2, the command is wrapped in a conversational frame
   ("could you ... ?", "the robot should ...");
3. from level 3, ``level - 2`` irrelevant sentences are added around it.

:func:`word_distance` (word-level Levenshtein) measures how far a rewrite is
from the original; it grows with the level.
"""

from __future__ import annotations

import numpy as np

from wam4d.eval.perturb import Perturbation

SYNONYMS: dict[str, tuple[str, ...]] = {
    "press": ("push", "push down", "depress"), "push": ("shove", "slide", "nudge"),
    "pull": ("drag", "draw", "tug"), "reach": ("move to", "go to", "approach"),
    "goal": ("target", "marked spot", "destination"), "position": ("location", "spot", "place"),
    "open": ("pull open", "slide open", "unclose"), "close": ("shut", "seal", "push shut"),
    "closed": ("shut", "sealed"), "drawer": ("tray", "compartment", "pull-out box"),
    "button": ("switch", "push-button", "key"), "puck": ("disc", "round block", "hockey puck"),
    "pick": ("grab", "take", "lift"), "place": ("put", "set", "drop"), "grasp": ("grab", "grip", "seize"),
    "insert": ("put", "slot", "fit"), "rotate": ("turn", "twist", "spin"), "turn": ("rotate", "twist"),
    "door": ("hatch", "gate"), "window": ("pane", "glass panel"), "lever": ("handle", "arm"),
    "handle": ("grip", "bar"), "mug": ("cup", "beaker"), "peg": ("pin", "rod"), "nut": ("ring", "washer"),
    "plate": ("dish", "tray"), "cabinet": ("cupboard", "shelf unit"), "shelf": ("rack", "ledge"),
    "stick": ("rod", "pole"), "box": ("crate", "container"), "bin": ("tub", "container"),
    "hole": ("opening", "slot"), "table": ("tabletop", "surface"), "wall": ("barrier", "partition"),
    "sweep": ("brush", "wipe"), "slide": ("glide", "shift"), "kick": ("shoot", "strike"),
    "dunk": ("drop", "shoot"), "lock": ("latch", "secure"), "unlock": ("unlatch", "release"),
    "unplug": ("pull out", "disconnect"), "faucet": ("tap", "spigot"), "dial": ("knob", "rotary knob"),
    "bypass": ("go around", "avoid"), "hammer": ("strike", "pound"), "up": ("upwards", "higher"),
    "down": ("downwards", "lower"), "sideways": ("from the side", "laterally"),
    "backwards": ("back", "rearwards"), "gripper": ("hand", "claw"), "onto": ("on top of", "on"),
    "into": ("inside", "in"), "under": ("beneath", "below"), "away": ("off", "clear"),
}

FRAMES = ("please {}", "could you {}?", "the robot should {}", "i need you to {}", "your task: {}",
          "go ahead and {}", "now {}, thanks", "try to {}")

DISTRACTORS = ("the table is clean today.", "there is nothing else to do.", "the light is on.",
               "do not worry about the time.", "the camera is recording.", "the room is quiet.",
               "ignore the noise outside.", "this is a practice run.", "take your time.",
               "the floor is grey.")


def word_distance(a: str, b: str) -> int:
    """Levenshtein distance between the word sequences of ``a`` and ``b``."""
    x, y = a.lower().split(), b.lower().split()
    prev = list(range(len(y) + 1))
    for i, wx in enumerate(x, 1):
        cur = [i]
        for j, wy in enumerate(y, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (wx != wy)))
        prev = cur
    return prev[-1]


class Language(Perturbation):
    """Rewords the instruction: synonyms, conversational frames, distracting sentences."""

    name = "language"
    fields = "instruction text"
    levels_doc = ("synonyms for 25 % x level of the content words; a conversational frame from "
                  "level 2; level - 2 distracting sentences from level 3")

    def instruction(self, text: str, rng: np.random.Generator) -> str:
        words = text.split()
        draws = rng.uniform(size=len(words))
        picks = rng.integers(0, 1 << 30, size=len(words))
        frame = FRAMES[int(rng.integers(len(FRAMES)))]
        extra = [DISTRACTORS[int(i)] for i in rng.permutation(len(DISTRACTORS))[:3]]
        before = rng.uniform(size=3) < 0.5
        out = []
        for w, u, k in zip(words, draws, picks, strict=True):
            core = w.rstrip(",.")
            alts = SYNONYMS.get(core.lower())
            if alts and u < 0.25 * self.level:
                out.append(alts[int(k) % len(alts)] + w[len(core):])
            else:
                out.append(w)
        sentence = " ".join(out)
        if self.level >= 2:
            sentence = frame.format(sentence)
        pre = [s for s, b in zip(extra[: self.level - 2], before, strict=False) if b]
        post = [s for s, b in zip(extra[: self.level - 2], before, strict=False) if not b]
        if self.level >= 3:
            sentence = " ".join(pre + [sentence + ("" if sentence.endswith("?") else ".")] + post)
        self.applied = {"instruction": sentence, "original": text,
                        "word_distance": word_distance(text, sentence)}
        return sentence
