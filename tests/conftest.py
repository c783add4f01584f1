"""Shared test helpers: one factory for the synthetic episodes the data, stage and training tests use.

Import it as `from conftest import make_episode` (pytest puts this folder on sys.path).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from romanflow_lite.datasets import Episode


@pytest.fixture(scope="module")
def one_thread():
    """Torch at one thread for a module (`pytestmark = pytest.mark.usefixtures("one_thread")`):
    tiny models gain nothing from a second thread, and on a shared 2-core machine it made such
    tests several times slower. The setting is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_episode(rng: np.random.Generator, T: int, obs_dim: int = 5, action_dim: int = 4, *,
                 task: str = "reach", operator: str = "clean", goal_id: int = 0, seed: int = 0,
                 success_at: int | None = None, rewards=None, dones=None, actions=None,
                 extra_obs: bool = False, random_dense: bool = False, **attrs) -> Episode:
    """A valid episode in the project's format, drawn from `rng` in a fixed order (obs, actions,
    dense reward).

    obs: N(0, 1) of shape (T + 1, obs_dim), split into obs / next_obs (`extra_obs` adds a second
    key, "extra", twice the first two dims). actions: U[-1, 1]^d, or `actions(obs, rng)`, or an
    array. Rewards and dones: given, or zero with success, reward and terminal at `success_at`.
    The success flags equal the dones; the dense reward is U[0, 10] with `random_dense`, else the
    reward. attrs: env metaworld, task, operator, goal_id, seed, plus any keyword given.
    """
    obs = rng.normal(size=(T + 1, obs_dim)).astype(np.float32)
    if actions is None:
        actions = rng.uniform(-1, 1, size=(T, action_dim))
    elif callable(actions):
        actions = actions(obs, rng)
    r = np.zeros(T, np.float32) if rewards is None else np.asarray(rewards, np.float32)
    d = np.zeros(T, np.uint8) if dones is None else np.asarray(dones, np.uint8)
    if success_at is not None:
        r[success_at], d[success_at] = 1.0, 1
    dense = rng.uniform(0, 10, size=T).astype(np.float32) if random_dense else r.copy()

    def split(o):
        return {"state": o, "extra": o[:, :2] * 2} if extra_obs else {"state": o}
    return Episode(obs=split(obs[:-1]), next_obs=split(obs[1:]),
                   actions=np.asarray(actions, np.float32), rewards=r, dones=d, success=d.copy(),
                   dense_rewards=dense,
                   attrs={"env": "metaworld", "task": task, "operator": operator, "goal_id": goal_id,
                          "seed": seed, **attrs})
