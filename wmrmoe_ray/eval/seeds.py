"""Seed banks. Evaluation seeds are fixed and disjoint from every training seed (DESIGN section 7).

- training seeds: ``0 <= seed < EVAL_SEED_BASE``;
- evaluation episode ``i`` of bank ``s`` (``wmrmoe eval --seed-bank s``):
  ``EVAL_SEED_BASE + s * BANK_SIZE + i``, the same seeds at every density so that densities and
  policies are compared on paired episodes.
"""

from __future__ import annotations

EVAL_SEED_BASE = 1_000_000_000
BANK_SIZE = 1_000_000
MAX_BANK = 999


def eval_seeds(episodes: int, bank: int = 0) -> list[int]:
    if not 0 <= bank <= MAX_BANK:
        raise ValueError(f"evaluation seed bank {bank} is out of range; use 0..{MAX_BANK}.")
    if not 1 <= episodes <= BANK_SIZE:
        raise ValueError(f"episodes={episodes} is out of range; use 1..{BANK_SIZE}.")
    start = EVAL_SEED_BASE + bank * BANK_SIZE
    return list(range(start, start + episodes))


def is_eval_seed(seed: int) -> bool:
    return seed >= EVAL_SEED_BASE


def check_training_seed(seed: int) -> int:
    """Return ``seed`` if it may be used for training, else raise ValueError."""
    if not 0 <= seed < EVAL_SEED_BASE:
        raise ValueError(
            f"training seed {seed} is out of range; training seeds lie in [0, {EVAL_SEED_BASE}) so "
            "that they never coincide with evaluation seeds."
        )
    return seed
