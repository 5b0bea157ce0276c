"""Seeding in one place: every random draw of a run derives from explicit seeds."""

from __future__ import annotations

import random
import zlib

import numpy as np
import torch


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (the library's own generators are
    seeded explicitly; this covers third-party code that draws from the globals)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def stable_seed(*parts) -> int:
    """A 31-bit seed from the parts' text (the same on every machine, unlike ``hash``)."""
    return zlib.crc32(repr(tuple(parts)).encode()) & 0x7FFFFFFF
