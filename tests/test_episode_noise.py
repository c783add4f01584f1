"""Noise keyed by episode (noise.EpisodeNoise, il.policy_fn, sim/rollout.py): an episode plays
the same actions, and so has the same outcome, whether it is evaluated in the full lockstep batch
or in a sample of a few episodes. That is what lets a committed evaluation be checked episode by
episode (the evaluation log's `outcomes`)."""
import numpy as np
import pytest
import torch

import romanflow_lite  # noqa: F401
from romanflow_lite import il
from romanflow_lite.config import FlowConfig
from romanflow_lite.noise import EpisodeNoise, standard_normal
from romanflow_lite.policy import FlowPolicy, GaussianBC
from romanflow_lite.sim import mt50
from romanflow_lite.sim import rollout as ev

pytestmark = pytest.mark.usefixtures("one_thread")

TASKS = ["reach", "button-press", "drawer-close", "pick-place"]
EPISODES, H, MAX_STEPS = 4, 5, 60


def test_each_row_is_its_own_stream():
    keys = np.array([[0, 0], [0, 1], [3, 0], [0, 0]])
    tasks = np.array([2, 2, 2, 5])
    full = EpisodeNoise(7, tasks, keys).draw((4, H, 4))
    alone = [EpisodeNoise(7, tasks[i:i + 1], keys[i:i + 1]).draw((1, H, 4))[0] for i in range(4)]
    for i in range(4):
        assert torch.equal(full[i], alone[i])  # a row's draw does not depend on the others
    # another chunk, episode, task or seed is another draw
    assert not torch.equal(full[0], full[1]) and not torch.equal(full[0], full[2])
    assert not torch.equal(full[0], full[3])
    assert not torch.equal(full[0], EpisodeNoise(8, tasks, keys).draw((4, H, 4))[0])
    # a plain generator still works through the same function, and float64 draws are float64
    gen = torch.Generator().manual_seed(0)
    assert torch.equal(standard_normal((2, 3), gen), torch.randn((2, 3), generator=torch.Generator().manual_seed(0)))
    assert EpisodeNoise(0, [1], [[0, 0]]).draw((1, 2), torch.float64).dtype == torch.float64


def test_bad_keys_are_refused():
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        EpisodeNoise(0, [1, 2], [[0, 0]])
    with pytest.raises(ValueError, match=">= 0"):
        EpisodeNoise(0, [1], [[-1, 0]])
    with pytest.raises(ValueError, match="2 keyed rows"):
        EpisodeNoise(0, [1, 2], [[0, 0], [1, 0]]).draw((3, 4))


def noisy_expert(tasks, seed: int, keyed: bool, noise: float = 0.6):
    """MetaWorld's experts held for the chunk plus noise: keyed (a row's own generator) or from
    one generator for the batch. Successes then vary from episode to episode."""
    expert = mt50.expert_policy(tasks)
    gen = torch.Generator().manual_seed(seed)

    def policy(obs, task_ids, keys=None):
        a = np.repeat(expert(obs, task_ids), H, axis=1)
        draw = EpisodeNoise(seed, task_ids, keys) if keyed else gen
        return np.clip(a + noise * standard_normal(a.shape, draw).numpy(), -1, 1)
    policy.episode_keys = keyed
    return policy


def run(policy, tasks, episodes, max_envs):
    return ev.evaluate(policy, tasks, episodes, seed=3, chunk=H, max_envs=max_envs, max_steps=MAX_STEPS,
                       progress=False)


def by_episode(r):
    return {(e["task"], e["episode"]): (e["success"], e["steps"]) for e in r.episodes}


def test_a_sample_replays_the_full_batchs_episodes():
    full = by_episode(run(noisy_expert(TASKS, 3, keyed=True), TASKS, EPISODES, max_envs=8))
    successes = sum(s for s, _ in full.values())
    assert 0 < successes < len(full)  # outcomes vary, so equal outcomes say something
    sample_tasks = ["drawer-close", "pick-place"]
    sample = by_episode(run(noisy_expert(sample_tasks, 3, keyed=True), sample_tasks, 2, max_envs=1))
    assert sample == {k: full[k] for k in sample}  # alone, one env per task, first two episodes

    # the same noise drawn for the whole batch gives other episodes in the sample
    full_b = by_episode(run(noisy_expert(TASKS, 3, keyed=False), TASKS, EPISODES, max_envs=8))
    sample_b = by_episode(run(noisy_expert(sample_tasks, 3, keyed=False), sample_tasks, 2, max_envs=1))
    assert sample_b != {k: full_b[k] for k in sample_b}


def recording(policy, log: dict):
    """`policy` (keyed), keeping each row's chunk under (task id, episode, chunk index)."""
    def call(obs, task_ids, keys=None):
        out = policy(obs, task_ids, keys=keys)
        for t, (e, c), a in zip(task_ids, keys, out):
            log[(int(t), int(e), int(c))] = a
        return out
    call.episode_keys = True
    return call


@pytest.mark.parametrize("kind", ["flow", "bc"])
def test_policy_fn_chunks_do_not_depend_on_the_batch(kind):
    torch.manual_seed(0)
    cfg = FlowConfig.at("smoke", chunk=H, action_dim=4)
    model = (FlowPolicy(mt50.OBS_DIM, 50, cfg) if kind == "flow"
             else GaussianBC(mt50.OBS_DIM, 50, H, 4)).eval()
    temperature = 0.7
    full, sample = {}, {}
    run(recording(il.policy_fn(model, temperature, seed=1), full), TASKS, 2, max_envs=8)
    run(recording(il.policy_fn(model, temperature, seed=1), sample), TASKS[1:2], 1, max_envs=1)
    assert sample and set(sample) <= set(full)
    for key, chunk in sample.items():  # batch 1 against batch 8: equal up to float rounding
        np.testing.assert_allclose(chunk, full[key], atol=1e-5)
    # called without keys (a notebook's own call), the policy draws from its one generator
    obs, ids = np.zeros((2, mt50.OBS_DIM), np.float32), np.array([0, 1])
    a = il.policy_fn(model, temperature, seed=1)(obs, ids)
    b = il.policy_fn(model, temperature, seed=1)(obs, ids)
    assert a.shape == (2, H, 4) and np.array_equal(a, b)
