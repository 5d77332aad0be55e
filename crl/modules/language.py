"""Instructions -> token ids, and the pooled instruction embedding ``L_pooled``.

The paper uses the LLM backbone's own input embeddings of the instruction, mean-pooled over the
sequence (no separate text encoder). Offline, the default tokenizer is byte-level with no merges
(every UTF-8 byte one token), built by the ``tokenizers`` library with no download; a pretrained
tokenizer loads from a path.
"""

from __future__ import annotations

from typing import Sequence

import torch
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

__all__ = ["build_byte_tokenizer", "DEFAULT_CORPUS", "load_tokenizer", "InstructionTokenizer", "masked_mean"]

PAD, BOS, EOS = "<pad>", "<s>", "</s>"


def build_byte_tokenizer(corpus: Sequence[str] = (), vocab_size: int = 512) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer built offline: 256 byte tokens + pad, bos, eos, plus merges
    learnt from ``corpus`` (none: one token per byte).

    Any text still tokenises (every byte has a token); merges only make the corpus' words short,
    which matters on a CPU, where instruction tokens are a large part of the LLM's sequence.

    Example:
        >>> build_byte_tokenizer()("pick")["input_ids"]
        [82, 75, 69, 77]
        >>> len(build_byte_tokenizer(["pick up the cube"] * 4)("pick up the cube")["input_ids"]) < 16
        True
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {PAD: 0, BOS: 1, EOS: 2, **{ch: i + 3 for i, ch in enumerate(alphabet)}}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    if corpus:
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size, special_tokens=[PAD, BOS, EOS], initial_alphabet=alphabet, show_progress=False
        )
        tok.train_from_iterator(list(corpus), trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD, bos_token=BOS, eos_token=EOS)


#: The default tokenizer's BPE corpus: the instructions of the first six registered tasks, frozen
#: here so that registering a task (or changing an instruction) never changes the vocabulary of a
#: new policy. The policy package does not read the task registry; a saved policy carries its own
#: tokenizer (``tokenizer/``) and is always reloaded with it.
DEFAULT_CORPUS = (
    "pick up the red cube and move it to the goal",
    "stack the red cube on top of the green cube",
    "push the blue cube to the red and white target",
    "pick up the peg and insert its orange end into the hole in the box",
    "with both arms, bring the red cube to the goal",
    "with both arms, place the green cube on the target and stack the blue cube on it",
)


def load_tokenizer(path: str | None) -> PreTrainedTokenizerBase:
    """``AutoTokenizer.from_pretrained(path)``, or for ``None`` the offline byte-level BPE with
    merges learnt from :data:`DEFAULT_CORPUS`."""
    if path is None:
        return build_byte_tokenizer(DEFAULT_CORPUS)
    tok = AutoTokenizer.from_pretrained(path)
    if tok.pad_token is None:  # LLaMA tokenizers ship without one
        tok.pad_token = tok.eos_token or tok.unk_token
    return tok


class InstructionTokenizer:
    """Tokenise a batch of instructions into right-padded ids and a mask, with a per-text cache.

    No special tokens by default: the policy places BOS itself, at the start of the whole LLM
    sequence; ``special_tokens=True`` for a text encoder that was trained with its own ([CLS] ... [SEP]).
    Instructions repeat (one per task), so each distinct string is tokenised once.

    Example:
        >>> ids, mask = InstructionTokenizer(build_byte_tokenizer())(["pick", "go"])
        >>> ids.shape, mask.sum(-1).tolist()
        (torch.Size([2, 4]), [4, 2])
    """

    def __init__(self, tokenizer: PreTrainedTokenizerBase, max_tokens: int = 64, special_tokens: bool = False):
        self.tokenizer, self.max_tokens, self.special_tokens = tokenizer, max_tokens, special_tokens
        self._cache: dict[str, list[int]] = {}

    def __call__(self, texts: Sequence[str], device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
        rows = [self._ids(t) for t in texts]
        length = max(len(r) for r in rows)
        ids = torch.full((len(rows), length), self.tokenizer.pad_token_id, dtype=torch.long)
        mask = torch.zeros(len(rows), length, dtype=torch.bool)
        for i, row in enumerate(rows):
            ids[i, : len(row)] = torch.tensor(row)
            mask[i, : len(row)] = True
        return ids.to(device), mask.to(device)

    def _ids(self, text: str) -> list[int]:
        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"language_instruction must be a non-empty string, got {text!r}")
        if text not in self._cache:
            self._cache[text] = self.tokenizer(
                text, add_special_tokens=self.special_tokens, truncation=True, max_length=self.max_tokens
            )["input_ids"]
        return self._cache[text]


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over valid positions: ``x`` (B, L, D), ``mask`` (B, L) bool -> (B, D)."""
    weights = mask.to(x.dtype).unsqueeze(-1)
    return (x * weights).sum(1) / weights.sum(1).clamp_min(1.0)
