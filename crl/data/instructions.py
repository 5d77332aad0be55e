"""Rewrite a training row's instruction with other words for what it names, and chain batch augmentations.

A policy learns the words its demos say. The colour suite's policies read "red" and "lift" and "box"
alike once the instruction tokens come from a pretrained text model (all-MiniLM-L6-v2), but not a
colour word they never trained on: ``benchmarks/instruction_following.py --template`` on a standardised
MiniLM policy, 40 held-out scenes, first-chunk top-1 (chance 25%): "pick up the {colour} cube and move it
to the goal" 97%, "grab the {colour} block and bring it to the target" 94% (verbs and noun changed),
"pick up the {synonym} cube and move it to the goal" 42% (the colour word alone changed: crimson,
emerald, azure, golden; ``benchmarks/results/instruction_following-words-colorpick-128px.json``).
:class:`InstructionSynonyms` trains on several words per colour (``crl.envs.tasks.COLOR_TRAIN_SYNONYMS``,
disjoint from the held-out ones), so the policy learns what the colour words share rather than four tokens.
:class:`WordDropout` drops the other words, so the policy cannot key on a training phrasing's exact words: a
static-embedding policy trained with ``curriculum.word_dropout=0.3`` followed every phrasing that keeps the
palette word as well as the training one, 96% first-chunk top-1, against 54-97% without
(``benchmarks/results/instruction_following-words-colorpick-128px-wordllama{,-dropout}.json``).
"""

from __future__ import annotations

import itertools
import re
from typing import Callable, Iterable, Mapping, Sequence

import torch
from tensordict import NonTensorStack, TensorDictBase

from crl import keys

__all__ = ["InstructionSynonyms", "WordDropout", "Chain", "instruction_variants", "row_instructions", "whole_words"]

Augment = Callable[[TensorDictBase, "torch.Generator | None"], TensorDictBase]


def whole_words(words: Iterable[str]) -> re.Pattern:
    """A pattern matching any of ``words`` as a whole word (never part of a longer one), as group 1."""
    return re.compile(r"\b(" + "|".join(map(re.escape, words)) + r")\b")


def row_instructions(batch: TensorDictBase) -> list[str]:
    """The instruction text of each row of ``batch`` (one instruction stored for all rows, or one each)."""
    texts = batch.get_non_tensor(keys.INSTRUCTION_KEY)
    return [texts] * batch.shape[0] if isinstance(texts, str) else list(texts)


class InstructionSynonyms:
    """Replace the words of a random share of a batch's instructions by their synonyms.

    ``__call__(batch, generator)`` takes a sampled batch with its instructions as text under
    ``language_instruction`` and returns it with each chosen row's words (whole words only) replaced,
    each occurrence by one of that word's synonyms drawn uniformly; the frames and actions are not
    touched (a synonym names the same cube). Apply it after :class:`~crl.data.recolour.CubeRecolour`,
    which rewrites the palette words themselves.

    Example:
        >>> swap = InstructionSynonyms({"red": ("scarlet", "ruby")}, share=1.0)
        >>> swap.rewrite("lift the red cube", torch.Generator().manual_seed(0)) in {"lift the scarlet cube", "lift the ruby cube"}
        True

    Args:
        synonyms: word -> the other words for it, e.g. ``COLOR_TRAIN_SYNONYMS``; no synonym may be a
            word of the table itself (a rewrite is never rewritten again).
        share: each row's chance of being rewritten, in (0, 1].
    """

    def __init__(self, synonyms: Mapping[str, Sequence[str]], share: float):
        if not 0.0 < share <= 1.0:
            raise ValueError(f"synonym share={share} must be in (0, 1] (0 turns the rewriting off: build none)")
        if not synonyms:
            raise ValueError("no words to rewrite: synonyms is empty")
        for word, others in synonyms.items():
            if not others or isinstance(others, str):
                raise ValueError(f"synonyms[{word!r}]={others!r} must be a non-empty list of words")
        self.synonyms = {word: tuple(others) for word, others in synonyms.items()}
        for word, others in self.synonyms.items():
            clash = sorted(set(others) & set(self.synonyms))
            if clash:
                raise ValueError(f"synonyms[{word!r}] has {clash}, which the table rewrites too: a synonym must be a new word")
        self.share = share
        self._words = whole_words(self.synonyms)

    @property
    def words(self) -> set[str]:
        """Every synonym the rewrite can write."""
        return {s for others in self.synonyms.values() for s in others}

    def rewrite(self, text: str, generator: torch.Generator | None = None) -> str:
        """``text`` with each occurrence of a table word replaced by one of its synonyms."""
        def pick(match: re.Match) -> str:
            others = self.synonyms[match.group(0)]
            return others[int(torch.randint(len(others), (), generator=generator))]
        return self._words.sub(pick, text)

    def variants(self, text: str) -> list[str]:
        """Every instruction the rewrite can make of ``text`` (``text`` first)."""
        parts = self._words.split(text)  # odd indices: the table's words
        choices = [(p,) if i % 2 == 0 else (p, *self.synonyms[p]) for i, p in enumerate(parts)]
        return ["".join(c) for c in itertools.product(*choices)]

    def __call__(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        texts = row_instructions(batch)
        chosen = torch.rand(batch.shape[0], generator=generator) < self.share
        for row in chosen.nonzero().flatten().tolist():
            texts[row] = self.rewrite(texts[row], generator)
        batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))
        return batch


class WordDropout:
    """Drop each word of a batch's instructions with probability ``p``, except the words that say what to do.

    Word dropout (Iyyer et al., 2015, for text classifiers): a policy that may lose any of "pick", "up",
    "cube", "goal" on any row cannot tie the named cube to one exact sequence of tokens, only to the words
    that are never dropped (``keep``: for the colour suite its colour words, the only ones that tell its
    tasks apart). A static-embedding policy trained without it followed "grab the {colour} cube and bring it
    to the goal" on 97% of new scenes and "grab the {colour} block and bring it to the target" on 54%: it had
    learnt the phrasings, not the colour word
    (``benchmarks/results/instruction_following-words-colorpick-128px-wordllama.json``). Words are split on
    whitespace (punctuation stays with its word, "goal," is the word "goal"); a row whose words would all go keeps
    its instruction.

    Example:
        >>> WordDropout(1.0, keep={"red"}).rewrite("lift the red cube")
        'red'

    Args:
        p: each droppable word's chance of being dropped, in (0, 1].
        keep: words never dropped (whole words, compared without punctuation).
    """

    def __init__(self, p: float, keep: Iterable[str]):
        if not 0.0 < p <= 1.0:
            raise ValueError(f"word dropout p={p} must be in (0, 1] (0 turns it off: build none)")
        self.p, self.keep = p, frozenset(keep)

    def rewrite(self, text: str, generator: torch.Generator | None = None) -> str:
        words = text.split()
        dropped = torch.rand(len(words), generator=generator) < self.p
        kept = [w for w, d in zip(words, dropped.tolist()) if not d or w.strip(".,;:!?") in self.keep]
        return " ".join(kept) if kept else text

    def __call__(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        texts = [self.rewrite(t, generator) for t in row_instructions(batch)]
        batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))
        return batch


class Chain:
    """Batch augmentations applied in order, each with the same generator."""

    def __init__(self, *augments: Augment):
        if not augments:
            raise ValueError("Chain() of no augmentations: pass at least one (or use none)")
        self.augments = augments

    def __call__(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        for augment in self.augments:
            batch = augment(batch, generator)
        return batch


def instruction_variants(texts: Iterable[str], augment: Augment | None) -> list[str]:
    """``texts`` and every rewrite of them ``augment`` can train on (its :class:`InstructionSynonyms`,
    alone or in a :class:`Chain`): the instructions a text encoder's standardisation is fitted on."""
    texts = list(dict.fromkeys(texts))
    parts = augment.augments if isinstance(augment, Chain) else (augment,)
    for part in parts:
        if isinstance(part, InstructionSynonyms):
            texts = list(dict.fromkeys(v for t in texts for v in part.variants(t)))
    return texts
