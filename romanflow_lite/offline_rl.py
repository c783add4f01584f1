"""Stage II of Algorithm 1: NF-IQL post-training, resumable to the same result.

    warm-up (actor frozen), `warmup_steps` times:
        y_j   = prefix_targets(r, d, sg V(c_{t+j+1}))                       eq. 7
        L_Q   = critic_loss(Q_m^(j)(c, a_{0:j}), y_j)                       eq. 8
        Q-bar = chunk_q(target critics)                                     eq. 9
        L_V   = expectile_loss(sg Q-bar - V(c), tau)                        eq. 10
        Polyak-update the target critics
    then `steps` joint updates: the same, plus for every actor
        w     = min(exp(beta A / s), clip),  A = Q-bar - V(c)               eq. 11
        L_pi  = weighted_nll(log pi(a | c), sg w)                           eq. 12

s is a running std of A when `adv_norm` is on (1 otherwise). Critics, V and each actor have
their own Adam and gradient clipping. The critics learn from dataset actions only, so they do
not depend on the actor: several actors (the AR-NF, a Gaussian IQL baseline, a plain-NLL
control with beta = 0) can share one critic run and see the same batches and weights.
Nothing is sampled from the policy: the stage never runs the flow's sequential inverse.

A run whose actors all have beta = 0 (the plain-NLL control) skips the critics and V: they
cannot change its actors. It still draws the same batches and training noise as an NF-IQL run
of the same seed (batches come from one generator, and the flow actor is the only one that
draws noise; a Gaussian's log-prob draws none), so the control and NF-IQL's flow see the same
data in the same order and differ only in the weights.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import NFIQLConfig
from .critics import CriticEnsemble, ValueNet
from .tools.files import load_checkpoint, save_checkpoint
from .nfiql import (advantage_weights, chunk_q, critic_loss, effective_sample_size,
                    expectile_loss, polyak_update, prefix_targets, weighted_nll)
from .trainer import check_finite, check_resumable

# Settings that shape the trajectory of a run; resuming under others is refused.
RESUME_FIELDS = ("warmup_steps", "steps", "batch_size", "critic_lr", "actor_lr", "actor_warmup",
                 "tau", "polyak", "adv_norm", "adv_norm_decay", "reward_scale", "grad_clip")


@dataclass
class Actor:
    """A policy to post-train with weights min(exp(beta A), clip); beta 0 is plain NLL."""

    model: nn.Module
    beta: float
    clip: float


def build_critics(obs_dim: int, n_tasks: int, chunk: int, action_dim: int, cfg: NFIQLConfig,
                  stats: dict, n_context: int = 2, seed: int = 0) -> tuple[CriticEnsemble, ValueNet]:
    """Fresh critics and V with the data's state normalisation."""
    torch.manual_seed(seed)
    critics = CriticEnsemble(cfg.n_critics, obs_dim=obs_dim, n_tasks=n_tasks, chunk=chunk,
                             action_dim=action_dim, n_context=n_context, width=cfg.critic_width,
                             depth=cfg.critic_depth, heads=cfg.critic_heads, hidden=cfg.value_hidden)
    value = ValueNet(obs_dim, n_tasks, n_context, context_dim=64, hidden=cfg.value_hidden)
    critics.set_normalization(stats["mean"], stats["std"])
    value.set_normalization(stats["mean"], stats["std"])
    return critics, value


def next_values(value: ValueNet, batch: dict) -> torch.Tensor:
    """V(c_{t+j+1}) for every prefix j, (B, H): the task does not change inside a window."""
    B, H, D = batch["next_obs"].shape
    return value(batch["next_obs"].reshape(B * H, D), batch["task"].repeat_interleave(H)).view(B, H)


def _actor_lr_factor(step: int, cfg: NFIQLConfig) -> float:
    """0 during the critic warm-up, then a linear ramp over actor_warmup steps, then 1."""
    joint = step - cfg.warmup_steps
    return 0.0 if joint < 0 else min(1.0, (joint + 1) / max(1, cfg.actor_warmup))


def fit_nfiql(critics: CriticEnsemble, value: ValueNet, actors: dict[str, Actor], data,
              cfg: NFIQLConfig, ckpt_path: str | Path, gamma: float, seed: int = 0,
              desc: str = "NF-IQL", stop_after: int | None = None, progress: bool = True) -> dict:
    """Run the warm-up and the joint phase to cfg.warmup_steps + cfg.steps, resuming from
    `ckpt_path` if it exists; return the history (means over each log interval).

    data: a ChunkDataset (windows cut by a time limit dropped: their bootstrap is unknown).
    History keys: step, phase, q_loss, v_loss, v_mean, adv_std, and per actor name
    `<name>/loss` (weighted NLL per dim), `<name>/nll` (unweighted), `<name>/w_mean`,
    `<name>/clipped` (fraction at the clip), `<name>/ess` (ESS / batch size).
    """
    from tqdm.auto import tqdm

    ckpt_path = Path(ckpt_path)
    total = cfg.warmup_steps + cfg.steps
    target = copy.deepcopy(critics).requires_grad_(False)
    q_opt = torch.optim.Adam(critics.parameters(), lr=cfg.critic_lr)
    v_opt = torch.optim.Adam(value.parameters(), lr=cfg.critic_lr)
    a_opt = {n: torch.optim.Adam(a.model.parameters(), lr=cfg.actor_lr) for n, a in actors.items()}
    rng = np.random.default_rng(seed)
    noise_gen = torch.Generator().manual_seed(seed)
    history: dict[str, list] = {}
    step, running, adv_var = 0, {}, None
    if ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        check_resumable(state, cfg, seed, ckpt_path, RESUME_FIELDS)
        settings = {n: [a.beta, a.clip] for n, a in actors.items()}
        if state["actor_settings"] != settings:
            raise ValueError(f"{ckpt_path}: the checkpoint trained actors (name: [beta, clip]) "
                             f"{state['actor_settings']}, now {settings}; delete it to train afresh")
        critics.load_state_dict(state["critics"])
        target.load_state_dict(state["target"])
        value.load_state_dict(state["value"])
        q_opt.load_state_dict(state["q_opt"])
        v_opt.load_state_dict(state["v_opt"])
        for n, a in actors.items():
            a.model.load_state_dict(state["actors"][n])
            a_opt[n].load_state_dict(state["a_opt"][n])
        rng.bit_generator.state = state["rng"]
        noise_gen.set_state(state["noise_rng"])
        history, step, running, adv_var = state["history"], state["step"], state["running"], state["adv_var"]

    def save():
        save_checkpoint({"critics": critics.state_dict(), "target": target.state_dict(),
                         "value": value.state_dict(), "q_opt": q_opt.state_dict(),
                         "v_opt": v_opt.state_dict(),
                         "actors": {n: a.model.state_dict() for n, a in actors.items()},
                         "a_opt": {n: o.state_dict() for n, o in a_opt.items()},
                         "rng": rng.bit_generator.state, "noise_rng": noise_gen.get_state(),
                         "history": history, "step": step, "running": running, "adv_var": adv_var,
                         "actor_settings": {n: [a.beta, a.clip] for n, a in actors.items()},
                         "config": cfg.to_dict(), "gamma": gamma, "seed": seed}, ckpt_path)

    def log(key, value_):
        running.setdefault(key, []).append(float(torch.as_tensor(value_).detach()))

    def critic_value_step(batch, step):
        # critics (eq. 7-8) and V (eq. 9-10)
        with torch.no_grad():
            y = prefix_targets(cfg.reward_scale * batch["rewards"], batch["dones"],
                               next_values(value, batch), gamma)
            q_bar = chunk_q(target(batch["obs"], batch["task"], batch["actions"]))
        q_loss = critic_loss(critics(batch["obs"], batch["task"], batch["actions"]), y)
        v = value(batch["obs"], batch["task"])
        v_loss = expectile_loss(q_bar - v, cfg.tau)
        for name, loss, opt, net in (("critic loss", q_loss, q_opt, critics),
                                     ("value loss", v_loss, v_opt, value)):
            check_finite(loss, step, f"the {name}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            check_finite(nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip), step,
                         f"the {name}'s gradient norm")
            opt.step()
        polyak_update(target, critics, cfg.polyak)

        # advantages of the dataset chunks (eq. 11), held fixed for the actors
        adv = q_bar - v.detach()
        nonlocal adv_var
        batch_var = float(adv.var()) if len(adv) > 1 else 0.0
        adv_var = batch_var if adv_var is None else (
            cfg.adv_norm_decay * adv_var + (1 - cfg.adv_norm_decay) * batch_var)
        log("q_loss", q_loss), log("v_loss", v_loss), log("v_mean", v.mean()), log("adv_std", adv.std())
        return adv / math.sqrt(adv_var + 1e-12) if cfg.adv_norm else adv

    def actor_step(batch, scaled, step):
        # actors (eq. 12), after the warm-up
        B, H, d = batch["actions"].shape
        lr_scale = _actor_lr_factor(step, cfg)
        if lr_scale > 0:
            for n, a in actors.items():
                w = advantage_weights(scaled, a.beta, a.clip)
                log_prob = a.model.log_prob(batch["obs"], batch["task"], batch["actions"],
                                            noise=True, generator=noise_gen)
                loss = weighted_nll(log_prob, w, H * d)
                check_finite(loss, step, f"actor {n}'s weighted NLL")
                for g in a_opt[n].param_groups:
                    g["lr"] = cfg.actor_lr * lr_scale
                a_opt[n].zero_grad(set_to_none=True)
                loss.backward()
                check_finite(nn.utils.clip_grad_norm_(a.model.parameters(), cfg.grad_clip), step,
                             f"actor {n}'s gradient norm")
                a_opt[n].step()
                log(f"{n}/loss", loss)
                log(f"{n}/nll", -log_prob.detach().mean() / (H * d))
                log(f"{n}/w_mean", w.mean())
                log(f"{n}/clipped", (w >= a.clip * (1 - 1e-6)).float().mean())
                log(f"{n}/ess", effective_sample_size(w) / B)

    critics.train(), value.train()
    for a in actors.values():
        a.model.train()
    end = total if stop_after is None else min(total, step + stop_after)
    bar = tqdm(range(step, end), desc=desc, initial=step, total=total, disable=not progress)
    needs_critics = not actors or any(a.beta > 0 for a in actors.values())
    for _ in bar:
        batch = data.sample(cfg.batch_size, rng)
        B, H, d = batch["actions"].shape
        if not needs_critics:
            scaled = torch.zeros(B)  # beta = 0: every weight is exp(0) = 1
        else:
            scaled = critic_value_step(batch, step)
        actor_step(batch, scaled, step)
        step += 1
        if step % cfg.log_every == 0 or step == total or step == cfg.warmup_steps:
            history.setdefault("step", []).append(step)
            history.setdefault("phase", []).append("warm-up" if step <= cfg.warmup_steps else "joint")
            for key in {*history, *running} - {"step", "phase"}:
                history.setdefault(key, [math.nan] * (len(history["step"]) - 1))
                values = running.get(key, [])
                history[key].append(float(np.mean(values)) if values else math.nan)
            running.clear()
            if needs_critics:
                bar.set_postfix(q=f"{history['q_loss'][-1]:.2e}", v=f"{history['v_mean'][-1]:.3f}")
        if step % cfg.ckpt_every == 0 or step == end:
            save()
    for net in (critics, value, *(a.model for a in actors.values())):
        net.eval()
    return history


def load_nfiql(ckpt_path: str | Path, critics: CriticEnsemble, value: ValueNet,
               actors: dict[str, nn.Module]) -> CriticEnsemble:
    """Load trained weights into the given modules; return the target critics (eq. 9 uses them)."""
    state = load_checkpoint(ckpt_path)
    critics.load_state_dict(state["critics"])
    value.load_state_dict(state["value"])
    target = copy.deepcopy(critics).requires_grad_(False)
    target.load_state_dict(state["target"])
    for n, model in actors.items():
        if n not in state["actors"]:
            raise KeyError(f"{ckpt_path}: no actor {n!r}; it holds {sorted(state['actors'])}")
        model.load_state_dict(state["actors"][n])
    for net in (critics, value, target, *actors.values()):
        net.eval()
    return target


@torch.no_grad()
def dataset_advantages(target: CriticEnsemble, value: ValueNet, data, idx,
                       batch_size: int = 1024) -> dict[str, np.ndarray]:
    """Q-bar, V and A = Q-bar - V for the windows `idx` of a ChunkDataset, in batches."""
    out = {"q_bar": [], "v": []}
    for i in range(0, len(idx), batch_size):
        batch = data.batch(idx[i:i + batch_size])
        out["q_bar"].append(chunk_q(target(batch["obs"], batch["task"], batch["actions"])).numpy())
        out["v"].append(value(batch["obs"], batch["task"]).numpy())
    res = {k: np.concatenate(v) for k, v in out.items()}
    res["adv"] = res["q_bar"] - res["v"]
    return res


def fit_expectiles(obs: np.ndarray, task: np.ndarray, q_bar: np.ndarray, taus, stats: dict,
                   n_tasks: int, steps: int = 500, batch_size: int = 512, lr: float = 1e-3,
                   hidden: int = 256, seed: int = 0) -> dict[float, np.ndarray]:
    """V_tau(c) for several tau at once: eq. 10 on frozen (c, Q-bar) pairs, one output per tau.

    A diagnostic for the advantage-weight widget (how the baseline moves with tau without
    retraining the critics), not part of training. Returns {tau: V_tau at the given pairs}.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    taus = [float(t) for t in taus]
    net = ValueNet(obs.shape[1], n_tasks, hidden=hidden, outputs=len(taus))
    net.set_normalization(stats["mean"], stats["std"])
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    obs_t, task_t = torch.as_tensor(obs), torch.as_tensor(task)
    q_t = torch.as_tensor(q_bar, dtype=torch.float32)
    for _ in range(steps):
        i = torch.as_tensor(rng.integers(len(q_t), size=batch_size))
        v = net(obs_t[i], task_t[i])
        loss = sum(expectile_loss(q_t[i] - v[:, k], tau) for k, tau in enumerate(taus))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        v = torch.cat([net(obs_t[i:i + 4096], task_t[i:i + 4096]) for i in range(0, len(q_t), 4096)])
    return {tau: v[:, k].numpy() for k, tau in enumerate(taus)}
