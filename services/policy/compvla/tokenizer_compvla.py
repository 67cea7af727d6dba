"""Tokenizers for CompVLA: the PaliGemma tokenizer (local directory or hub id) and a tiny one.

The tiny tokenizer is built here, without any download, with the `tokenizers` package: a
word-level vocabulary over the task instructions, wrapped as a transformers
`PreTrainedTokenizerFast`. The tiny preset and the tests use it; ids fit a 128-token vocabulary.
"""

from __future__ import annotations

from functools import lru_cache

TINY_TOKENIZER = "compvla:tiny"

# Ids 0..3 are special; the words below follow in this order (stable ids across runs).
_SPECIAL = ["<pad>", "<unk>", "<bos>", "<eos>"]
_INSTRUCTIONS = [
    "erase the whiteboard",
    "pivot the box up against the fixture",
    "press the dispenser button to dispense a cup",
    "put the cube on the target square",
    "wipe the board clean",
    "pick up the cube and place it on the square",
    "push open close move left right forward back down stop",
]


def tiny_vocabulary() -> list[str]:
    words: list[str] = []
    for sentence in _INSTRUCTIONS:
        for word in sentence.lower().split():
            if word not in words:
                words.append(word)
    return _SPECIAL + words


@lru_cache(maxsize=1)
def build_tiny_tokenizer():
    """A word-level tokenizer (lower-cased, whitespace split, <bos> prepended) as PreTrainedTokenizerFast."""
    from tokenizers import Tokenizer, normalizers, pre_tokenizers, processors
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    vocab = {word: i for i, word in enumerate(tiny_vocabulary())}
    tok = Tokenizer(WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", vocab["<bos>"])])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>", eos_token="<eos>"
    )


def load_tokenizer(name: str):
    """The tokenizer named by the config: the tiny one, or AutoTokenizer (local dir or hub id)."""
    if name == TINY_TOKENIZER:
        return build_tiny_tokenizer()
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(name)
