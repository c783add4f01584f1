"""The chunk dataset D_H of paper eq. 1: overlapping windows of H steps over the episodes of
a dataset (datasets.py), with the per-step arrays HUBL needs (hubl.step_fields); and the state
statistics of the flat context.

    flat_obs       the chosen observation keys concatenated into one context vector per step
    obs_stats      mean and std of that context over episodes (the policies' normalisation)
    ChunkDataset   D_H: a window per step, padding and masking rules in its docstring
"""
from __future__ import annotations

import numpy as np
import torch

from .datasets import Episode, check_finite
from .hubl import step_fields


def obs_stats(episodes: list[Episode], obs_keys: list[str], min_std: float = 1e-6) -> dict[str, np.ndarray]:
    """Mean and std of the flat context (obs_keys concatenated), std floored for constant dims."""
    x = np.concatenate([flat_obs(ep.obs, obs_keys, "obs_stats") for ep in episodes]).astype(np.float64)
    return {"mean": x.mean(0).astype(np.float32), "std": np.maximum(x.std(0), min_std).astype(np.float32)}


def flat_obs(obs: dict[str, np.ndarray], obs_keys: list[str], where: str = "") -> np.ndarray:
    """Concatenate the chosen observation keys into one (T, sum k) float32 array."""
    missing = [k for k in obs_keys if k not in obs]
    if missing:
        raise KeyError(f"{where}: obs key(s) {missing} not found; available: {sorted(obs)}")
    return np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in obs_keys], axis=1)


class ChunkDataset(torch.utils.data.Dataset):
    """D_H of paper eq. 1: one window of H steps for every step t of every episode.

    Per window starting at step t of an episode with T steps::

        obs       (D,)     context c_t: obs_keys concatenated (normalise in the model)
        task      ()       task id, task_index[episode.attrs["task"]]
        actions   (H, d)   a_t .. a_{t+H-1}
        rewards   (H,)     r_{t+j}
        dones     (H,)     d_{t+j}
        next_obs  (H, D)   c_{t+j+1}, the context after prefix j (the prefix TD target's bootstrap)
        mask      (H,)     1 where position j is a real step of this episode
        returns   (H,)     Monte Carlo G_{t+j} (hubl.mc_returns)
        mc_return_next (H,) G_{t+j+1}, the return after step t+j (0 after the episode's last step)
        hubl_rank (H,)     lambda_n / alpha of the window's episode: its score's rank among this
                           dataset's episodes (hubl.rank_lambdas with alpha 1), in (0, 1]
        episode, t ()      which episode (index into `episodes`) and step

    Decisions. Windows never cross episodes. Windows that run past the end are kept (so the last
    steps before a success, the most informative ones, are chunk starts too): position j is valid
    while t + j < T and no earlier position of the window was a terminal; the terminal itself is
    valid (done 1, reward 1). Positions after the last valid one are padding: they repeat the last
    valid step's action, next context, done flag and hubl_rank, with reward, return and
    mc_return_next 0. So after a terminal a prefix target y_j = sum gamma^i r + gamma^(j+1)
    prod(1 - d) V keeps the terminal's value (an absorbing state), and past a time-limit end done
    stays 0 (mask those positions: their bootstrap is unknown). `drop_truncated=True` drops the
    windows cut by a time-limit end (those cut by a terminal are complete and stay). Padded
    actions are stand-ins: mask them out of any per-position loss. HUBL's relabeled reward
    r + gamma (1 - d) lambda G_{t+1} is 0 on padding too and its discount 0 after a terminal, so
    the relabeled prefix targets keep the same absorbing state.

    HUBL ranks the episodes given here (build it from the training split's episodes); the
    returns use this dataset's `gamma`, which must be the critic's.

    All per-step arrays are precomputed over the concatenated episodes (attributes `obs`,
    `next_obs`, `actions`, `rewards`, `dones`, `returns`, `mc_return_next`, `hubl_rank`, `task`,
    `episode`, `t`), so a batch is a
    few numpy gathers. `positions(idx)` gives the step indices behind a batch, to gather other
    per-step arrays (such as HUBL-relabeled rewards) with the same padding.
    """

    def __init__(self, episodes: list[Episode], H: int, obs_keys: list[str], task_index: dict[str, int],
                 gamma: float = 0.99, drop_truncated: bool = False):
        if not episodes:
            raise ValueError("ChunkDataset: no episodes")
        if int(H) != H or H < 1:
            raise ValueError(f"ChunkDataset: chunk length H must be a positive integer, got {H}")
        if not obs_keys:
            raise ValueError("ChunkDataset: obs_keys is empty")
        self.H, self.obs_keys, self.task_index, self.gamma = int(H), list(obs_keys), dict(task_index), gamma
        tasks = []
        for i, ep in enumerate(episodes):
            task = ep.attrs.get("task")
            if task not in self.task_index:
                raise KeyError(f"ChunkDataset: episode {i} ({ep.attrs.get('demo', 'no demo name')}) has task "
                               f"{task!r}, not in task_index ({len(self.task_index)} tasks, e.g. {sorted(self.task_index)[:5]})")
            tasks.append(self.task_index[task])
        where = [f"ChunkDataset episode {i} ({ep.attrs.get('demo', '')})" for i, ep in enumerate(episodes)]
        lengths = np.array([len(ep) for ep in episodes])
        widths = [ep.actions.shape[1] for ep in episodes]
        if len(set(widths)) != 1:
            i = next(i for i, w in enumerate(widths) if w != widths[0])
            raise ValueError(f"{where[i]}: actions have width {widths[i]}, episode 0 has {widths[0]}")
        for ep, w in zip(episodes, where):  # HUBL's returns and ranks need finite rewards
            check_finite(np.asarray(ep.rewards, dtype=np.float64), f"{w}: rewards")
            check_finite(np.asarray(ep.dones, dtype=np.float64), f"{w}: dones")
        self.obs = np.concatenate([flat_obs(ep.obs, obs_keys, w) for ep, w in zip(episodes, where)])
        self.next_obs = np.concatenate([flat_obs(ep.next_obs, obs_keys, w) for ep, w in zip(episodes, where)])
        self.actions = np.concatenate([ep.actions for ep in episodes]).astype(np.float32)
        self.rewards = np.concatenate([ep.rewards for ep in episodes]).astype(np.float32)
        self.dones = np.concatenate([ep.dones for ep in episodes]).astype(np.float32)
        fields = step_fields([ep.rewards for ep in episodes], [ep.dones for ep in episodes], gamma)
        self.returns, self.mc_return_next = fields["returns"], fields["mc_return_next"]
        self.hubl_rank = fields["hubl_rank"]
        self.episode = np.repeat(np.arange(len(episodes)), lengths)
        self.task = np.repeat(np.asarray(tasks, dtype=np.int64), lengths)
        self.t = np.concatenate([np.arange(n) for n in lengths])

        # stop[s]: one past the last step a window starting at s may use (episode end, or the
        # step after the first terminal at or after s).
        n = len(self.actions)
        ep_end = np.repeat(np.cumsum(lengths), lengths)
        terminals = np.append(np.flatnonzero(self.dones), n)  # sentinel n: "no terminal ahead"
        k = np.searchsorted(terminals, np.arange(n))  # first terminal at or after s
        next_term = terminals[k]
        stop = np.minimum(ep_end, next_term + 1)
        n_valid = np.minimum(self.H, stop - np.arange(n))
        keep = np.ones(n, dtype=bool)
        if drop_truncated:  # keep full windows and those that end on a terminal
            keep = (n_valid == self.H) | (self.dones[np.arange(n) + n_valid - 1] == 1)
        self.starts = np.flatnonzero(keep)
        self.n_valid = n_valid[keep]
        self.num_episodes = len(episodes)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def __len__(self) -> int:
        return len(self.starts)

    def positions(self, idx) -> tuple[np.ndarray, np.ndarray]:
        """Per-step indices (B, H) behind windows `idx` (padding repeats the last valid step) and the mask."""
        idx = np.asarray(idx)
        start, n = self.starts[idx], self.n_valid[idx]
        j = np.arange(self.H)
        mask = j < n[..., None]
        return start[..., None] + np.minimum(j, n[..., None] - 1), mask

    def window(self, idx) -> dict[str, np.ndarray]:
        """The windows `idx` as numpy arrays (see the class docstring for keys and shapes)."""
        pos, mask = self.positions(idx)
        start = self.starts[np.asarray(idx)]
        return {
            "obs": self.obs[start], "task": self.task[start],
            "actions": self.actions[pos],
            "rewards": np.where(mask, self.rewards[pos], 0.0).astype(np.float32),
            "dones": self.dones[pos],
            "next_obs": self.next_obs[pos],
            "mask": mask.astype(np.float32),
            "returns": np.where(mask, self.returns[pos], 0.0).astype(np.float32),
            "mc_return_next": np.where(mask, self.mc_return_next[pos], 0.0).astype(np.float32),
            "hubl_rank": self.hubl_rank[pos],
            "episode": self.episode[start], "t": self.t[start],
        }

    def batch(self, idx) -> dict[str, torch.Tensor]:
        """The windows `idx` as torch tensors (float32; task, episode, t as int64)."""
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.window(idx).items()}

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.window(int(i))

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A batch of windows drawn uniformly with replacement."""
        return self.batch(rng.integers(len(self), size=batch_size))
