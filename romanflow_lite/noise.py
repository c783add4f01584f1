"""Sampling noise keyed by episode: the draw an episode's chunk gets does not depend on which
other episodes share its batch.

A sampling policy turns standard normal noise into a chunk (the flows' z, Gaussian BC's eps).
Drawn from one generator for the whole batch, the noise an episode meets depends on its row in
the batch, so on how many envs step together, on the other tasks evaluated with it and on the
order episodes finish. `EpisodeNoise` draws each row from its own generator, seeded by

    (stage seed, task id, episode index, chunk index within the episode),

so an episode meets the same noise whether it is evaluated alone, with a few others or in the
full lockstep batch of its evaluation, and its actions are the same up to the rounding of a
matrix product at another batch size (1e-7 at most where measured): a sample of a committed
evaluation can be replayed episode by episode (`tools/report/replay.py`).

    noise = EpisodeNoise(seed, task_ids, keys)      # keys: (N, 2) [episode, chunk] per row
    z = temperature * standard_normal((N, H, d), noise, dtype, device)

`standard_normal` takes a torch.Generator (or None) as well, so every model's sampling code has
one path for both.
"""
from __future__ import annotations

import numpy as np
import torch


class EpisodeNoise:
    """Per-row generators for a batch of N rows: row i is seeded by (seed, task_ids[i],
    keys[i, 0] = episode index, keys[i, 1] = chunk index)."""

    def __init__(self, seed: int, task_ids, keys):
        task_ids = np.asarray(task_ids, dtype=np.int64).reshape(-1)
        keys = np.asarray(keys, dtype=np.int64)
        if keys.ndim != 2 or keys.shape != (len(task_ids), 2):
            raise ValueError(f"EpisodeNoise: keys must have shape ({len(task_ids)}, 2) "
                             f"[episode, chunk] per row, got {keys.shape}")
        if (keys < 0).any() or (task_ids < 0).any() or int(seed) < 0:
            raise ValueError("EpisodeNoise: seed, task ids and keys must be >= 0")
        self.seed = int(seed)
        self.rows = [(int(t), int(e), int(c)) for t, (e, c) in zip(task_ids, keys)]

    def __len__(self) -> int:
        return len(self.rows)

    def row_seed(self, row: int) -> int:
        """The 64-bit seed of row `row`, mixed by numpy's SeedSequence (distinct keys give
        independent streams, unlike a sum or a product of the key's parts)."""
        entropy = [self.seed, *self.rows[row]]
        return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0])

    def draw(self, shape, dtype=torch.float32, device=None) -> torch.Tensor:
        """Standard normal noise of `shape` = (N, ...): row i from its own generator."""
        shape = tuple(shape)
        if not shape or shape[0] != len(self.rows):
            raise ValueError(f"EpisodeNoise: {len(self.rows)} keyed rows, asked for shape {shape}")
        out = torch.empty(shape, dtype=dtype)
        for i in range(len(self.rows)):
            gen = torch.Generator().manual_seed(self.row_seed(i))
            out[i] = torch.randn(shape[1:], generator=gen, dtype=dtype)
        return out.to(device) if device is not None else out


def standard_normal(shape, generator: torch.Generator | EpisodeNoise | None = None,
                    dtype=torch.float32, device=None) -> torch.Tensor:
    """N(0, I) noise of `shape`: from `generator` (a torch.Generator or None: one stream for
    the batch) or, for an EpisodeNoise, each row from its own keyed generator."""
    if isinstance(generator, EpisodeNoise):
        return generator.draw(shape, dtype, device)
    return torch.randn(shape, generator=generator, dtype=dtype, device=device)
