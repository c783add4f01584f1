"""Stage II of Algorithm 1: NF-IQL post-training as a learner for `trainer.fit`.

    NFIQL.update(batch), in this order:
        critic_step   y_j = prefix_targets(r, d, sg V(c_{t+j+1}))                       eq. 8
                      hubl_alpha > 0: y_j = hubl_prefix_targets(r~, gamma~, sg V)       hubl.py
                      L_Q = critic_loss(Q_m^(j)(c, a_{0:j}), y_j)                       eq. 9
        value_step    Q-bar = chunk_q(target critics)                                  eq. 10
                      L_V = expectile_loss(sg Q-bar - V(c), tau)                        eq. 11
        polyak_update of the target critics
        advantages    A = Q-bar - V(c), divided by a running std s of A if adv_norm
        actor_step    w = min(exp(beta A / s), clip)                                    eq. 12
                      L_pi = weighted_nll(log pi(a | c), sg w), for every actor         eq. 13

The first `warmup_steps` updates train the critics and V only (the actors' learning rate is 0,
then ramps up over `actor_warmup` steps); `steps` joint updates follow. Critics, V and each actor
have their own Adam and gradient clipping. The critics learn from dataset actions only, so they
do not depend on the actor: several actors (the AR-NF, a Gaussian IQL baseline, a plain-NLL
control with beta = 0) can share one critic run and see the same batches and weights.
Nothing is sampled from the policy: the stage never runs the flow's sequential inverse.

HUBL (cfg.hubl_alpha > 0): lambda = hubl_alpha * the batch's `hubl_rank`, and the critics regress
on the relabeled targets built from the batch's `mc_return_next` (G_{t+1}); the data must be
windowed with gamma = cfg.gamma (checked on every batch). With hubl_alpha 0 the step is eq. 8's,
unchanged. hubl_alpha is one of the run's settings (checked on resume) whatever its value.

A run whose actors all have beta = 0 (the plain-NLL control) skips the critics and V: they
cannot change its actors. It still draws the same batches and training noise as an NF-IQL run
of the same seed (`trainer.fit` samples every batch from one generator, and the flow actor is
the only one that draws noise; a Gaussian's log-prob draws none), so the control and NF-IQL's
flow see the same data in the same order and differ only in the weights.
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
from .il import policy_config
from .base.files import load_checkpoint
from .hubl import hubl_prefix_targets, relabel
from .nfiql import (advantage_weights, chunk_q, clipped_fraction, critic_loss,
                    effective_sample_size, expectile_loss, polyak_update, prefix_targets,
                    weighted_nll)
from .trainer import Learner, check_model_config, gradient_step, load_error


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
    value = ValueNet(obs_dim, n_tasks, n_context, context_dim=cfg.value_width,
                     hidden=cfg.value_hidden)
    critics.set_normalization(stats["mean"], stats["std"])
    value.set_normalization(stats["mean"], stats["std"])
    return critics, value


def critic_config(critics: CriticEnsemble, value: ValueNet) -> dict:
    """The sizes that shape the critics and V, read off the modules and named by the
    NFIQLConfig field (or data size) they come from, as `build_critics` uses them."""
    q = critics.members[0]
    return {"obs_dim": q.encoder.obs_dim, "n_tasks": q.encoder.n_tasks, "chunk": q.chunk,
            "action_dim": q.action_dim, "n_context": q.n_context,
            "NFIQLConfig": {"n_critics": len(critics.members), "critic_width": q.encoder.context_dim,
                            "critic_depth": len(q.body.layers),
                            "critic_heads": q.body.layers[0].attn.heads,
                            "value_hidden": value.encoder.hidden,
                            "value_width": value.encoder.context_dim}}


def next_values(value: ValueNet, batch: dict) -> torch.Tensor:
    """V(c_{t+j+1}) for every prefix j, (B, H): the task does not change inside a window."""
    B, H, D = batch["next_obs"].shape
    return value(batch["next_obs"].reshape(B * H, D), batch["task"].repeat_interleave(H)).view(B, H)


def check_window_gamma(batch: dict, gamma: float) -> None:
    """Refuse windows whose returns were computed with another discount than the critic's.

    G_t = r_t + gamma (1 - d_t) G_{t+1} holds at every window's first (always real) step only
    for the gamma the ChunkDataset was built with."""
    missing = [k for k in ("mc_return_next", "hubl_rank", "returns") if k not in batch]
    if missing:
        raise KeyError(f"NFIQL: hubl_alpha > 0 needs the batch keys {missing} (a ChunkDataset "
                       f"batch); the batch has {sorted(batch)}")
    G, r, d, G_next = (batch[k][:, 0] for k in ("returns", "rewards", "dones", "mc_return_next"))
    if not torch.allclose(G, r + gamma * (1 - d) * G_next, rtol=1e-4, atol=1e-6):
        raise ValueError(f"NFIQL: the batch's returns were not computed with NFIQLConfig.gamma "
                         f"{gamma}; build the ChunkDataset with gamma={gamma}")


def adv_scale(adv_var: float, adv_norm: bool = True) -> float:
    """What A is divided by before eq. 12's weights: the running std of A where adv_norm, else 1.
    The floor makes a run whose advantages are all equal (a dataset without a reward in its
    sampled windows) give A / s = 0 and uniform weights rather than 0 / 0."""
    if not adv_norm:
        return 1.0
    if adv_var is None or not adv_var >= 0:
        raise ValueError(f"adv_scale: adv_var must be a variance >= 0, got {adv_var!r}")
    return math.sqrt(adv_var + 1e-12)


class NFIQL(Learner):
    """NF-IQL post-training of `actors` (name -> Actor) with prefix critics and V (trainer.fit).

        agent = NFIQL(critics, value, actors, cfg)
        history = trainer.fit(agent, data.train, ckpt_path, seed=seed)
        target = load_nfiql(ckpt_path, critics, value, {n: a.model for n, a in actors.items()})

    Everything but each actor's beta and clip comes from cfg, the discount gamma included.
    History: step, phase ("warm-up" / "joint"), q_loss, v_loss, v_mean, adv_std, and per actor
    `<name>/loss` (weighted NLL per dim), `<name>/nll` (unweighted), `<name>/w_mean`,
    `<name>/clipped` (fraction at the clip), `<name>/ess` (ESS / batch size); means over each
    log interval, NaN for the actors' terms during the warm-up.
    """

    # the settings that shape the trajectory of a run (checked on resume, with each actor's)
    RESUME_FIELDS = ("warmup_steps", "steps", "batch_size", "critic_lr", "actor_lr", "actor_warmup",
                     "gamma", "tau", "polyak", "adv_norm", "adv_norm_decay", "reward_scale",
                     "grad_clip", "hubl_alpha")
    postfix = {"q": "q_loss", "v": "v_mean"}
    optimizer_keys = ("q_opt", "v_opt", "a_opt")
    stand_ins = {"critics": "target"}  # eq. 10-12 and every later notebook read the target critics

    def __init__(self, critics: CriticEnsemble, value: ValueNet, actors: dict[str, Actor],
                 cfg: NFIQLConfig):
        self.critics, self.value, self.actors, self.cfg = critics, value, actors, cfg
        self.target = copy.deepcopy(critics).requires_grad_(False)
        self.q_opt = torch.optim.Adam(critics.parameters(), lr=cfg.critic_lr)
        self.v_opt = torch.optim.Adam(value.parameters(), lr=cfg.critic_lr)
        self.a_opt = {n: torch.optim.Adam(a.model.parameters(), lr=cfg.actor_lr)
                      for n, a in actors.items()}
        self.adv_var = None  # running variance of A (eq. 12's s^2); None before the first batch
        self.steps, self.batch_size = cfg.warmup_steps + cfg.steps, cfg.batch_size
        self.log_every, self.ckpt_every = cfg.log_every, cfg.ckpt_every
        self.log_at = (cfg.warmup_steps,)  # no history row mixes the warm-up and the joint phase
        self.precision = cfg.precision  # every pass of `update`; read-outs and losses stay fp32
        # with beta = 0 every weight is exp(0) = 1 whatever the critics say
        self.needs_critics = not actors or any(a.beta > 0 for a in actors.values())

    def settings(self) -> dict:
        actors = {f"actor {n} [beta, clip]": [a.beta, a.clip] for n, a in self.actors.items()}
        return {**{k: getattr(self.cfg, k) for k in self.RESUME_FIELDS}, **actors}

    def model_config(self) -> dict:
        return {**critic_config(self.critics, self.value),
                "actors": {n: policy_config(a.model) for n, a in self.actors.items()}}

    def update(self, batch: dict, step: int, noise_gen: torch.Generator) -> dict:
        """One step of Algorithm 1's stage II: critics, V, the target critics, then the actors.
        Each step's forward passes run under `self.autocast()`, its backward and Adam after."""
        logged = {}
        if self.needs_critics:
            logged["q_loss"] = self.critic_step(batch, step)
            q_bar, v, logged["v_loss"] = self.value_step(batch, step)
            polyak_update(self.target, self.critics, self.cfg.polyak)
            scaled, logged["v_mean"], logged["adv_std"] = self.advantages(q_bar, v)
        else:
            scaled = torch.zeros(len(batch["actions"]))
        lr_scale = self.actor_lr_factor(step)
        if lr_scale > 0:
            for name in self.actors:
                logged.update(self.actor_step(name, batch, scaled, lr_scale, step, noise_gen))
        return logged

    def critic_step(self, batch: dict, step: int) -> torch.Tensor:
        """Eq. 8-9: every prefix critic Q_m^(j) regressed on y_j, bootstrapped from V before
        V's own step of this update."""
        with self.autocast():
            with torch.no_grad():
                if self.cfg.hubl_alpha > 0:
                    y = self.hubl_targets(batch)
                else:
                    y = prefix_targets(self.cfg.reward_scale * batch["rewards"], batch["dones"],
                                       next_values(self.value, batch), self.cfg.gamma)
            q_loss = critic_loss(self.critics(batch["obs"], batch["task"], batch["actions"]), y)
        gradient_step(q_loss, self.q_opt, self.cfg.grad_clip, step, "the critic loss")
        return q_loss

    def hubl_targets(self, batch: dict) -> torch.Tensor:
        """The prefix targets on HUBL-relabeled rewards and discounts, (B, H)."""
        check_window_gamma(batch, self.cfg.gamma)
        scale = self.cfg.reward_scale  # G is linear in r, so it scales with r
        rewards, discounts = relabel(scale * batch["rewards"], batch["dones"],
                                     scale * batch["mc_return_next"],
                                     self.cfg.hubl_alpha * batch["hubl_rank"], self.cfg.gamma)
        return hubl_prefix_targets(rewards, discounts, next_values(self.value, batch))

    def value_step(self, batch: dict, step: int):
        """Eq. 10-11: V(c) to the tau-expectile of Q-bar from the target critics; (Q-bar, V, L_V)."""
        with self.autocast():
            with torch.no_grad():
                q_bar = chunk_q(self.target(batch["obs"], batch["task"], batch["actions"]))
            v = self.value(batch["obs"], batch["task"])
            v_loss = expectile_loss(q_bar - v, self.cfg.tau)
        gradient_step(v_loss, self.v_opt, self.cfg.grad_clip, step, "the value loss")
        return q_bar, v.detach(), v_loss

    def advantages(self, q_bar: torch.Tensor, v: torch.Tensor):
        """A = Q-bar - V of the dataset chunks (eq. 12), held fixed for the actors, divided by the
        running std of A if adv_norm (so beta reads on that scale); returns (A / s, mean V, std A)."""
        adv = q_bar - v
        batch_var = float(adv.var()) if len(adv) > 1 else 0.0
        decay = self.cfg.adv_norm_decay
        self.adv_var = (batch_var if self.adv_var is None
                        else decay * self.adv_var + (1 - decay) * batch_var)
        return adv / adv_scale(self.adv_var, self.cfg.adv_norm), v.mean(), adv.std()

    def actor_lr_factor(self, step: int) -> float:
        """0 during the critic warm-up, then a linear ramp over actor_warmup steps, then 1."""
        joint = step - self.cfg.warmup_steps
        return 0.0 if joint < 0 else min(1.0, (joint + 1) / max(1, self.cfg.actor_warmup))

    def actor_step(self, name: str, batch: dict, scaled: torch.Tensor, lr_scale: float, step: int,
                   noise_gen: torch.Generator) -> dict:
        """Eq. 12-13: the NLL of the dataset chunks weighted by w = min(exp(beta A), clip)."""
        actor, opt = self.actors[name], self.a_opt[name]
        B, H, d = batch["actions"].shape
        w = advantage_weights(scaled, actor.beta, actor.clip)
        with self.autocast():
            log_prob = actor.model.log_prob(batch["obs"], batch["task"], batch["actions"],
                                            noise=True, generator=noise_gen)
            loss = weighted_nll(log_prob, w, H * d)
        for group in opt.param_groups:
            group["lr"] = self.cfg.actor_lr * lr_scale
        gradient_step(loss, opt, self.cfg.grad_clip, step, f"actor {name}'s weighted NLL")
        return {f"{name}/loss": loss, f"{name}/nll": -log_prob.detach().mean() / (H * d),
                f"{name}/w_mean": w.mean(), f"{name}/clipped": clipped_fraction(w, actor.clip),
                f"{name}/ess": effective_sample_size(w) / B}

    def log_extras(self, step: int) -> dict:
        return {"phase": "warm-up" if step <= self.cfg.warmup_steps else "joint"}

    def state_dict(self) -> dict:
        return {"critics": self.critics.state_dict(), "target": self.target.state_dict(),
                "value": self.value.state_dict(), "q_opt": self.q_opt.state_dict(),
                "v_opt": self.v_opt.state_dict(),
                "actors": {n: a.model.state_dict() for n, a in self.actors.items()},
                "a_opt": {n: o.state_dict() for n, o in self.a_opt.items()},
                "adv_var": self.adv_var}

    def load_state_dict(self, state: dict) -> None:
        self.critics.load_state_dict(state["critics"])
        self.target.load_state_dict(state["target"])
        self.value.load_state_dict(state["value"])
        self.q_opt.load_state_dict(state["q_opt"])
        self.v_opt.load_state_dict(state["v_opt"])
        for n, a in self.actors.items():
            a.model.load_state_dict(state["actors"][n])
            self.a_opt[n].load_state_dict(state["a_opt"][n])
        self.adv_var = state["adv_var"]

    def train(self, mode: bool = True) -> None:
        for net in (self.critics, self.value, *(a.model for a in self.actors.values())):
            net.train(mode)


def load_nfiql(ckpt_path: str | Path, critics: CriticEnsemble, value: ValueNet,
               actors: dict[str, nn.Module]) -> CriticEnsemble:
    """Load trained weights into the given modules (any subset of the run's actors); return the
    target critics (eq. 10 uses them). A checkpoint made with other sizes or actor kinds is
    refused in one line that names the setting."""
    state = load_checkpoint(ckpt_path)
    missing = sorted({"critics", "target", "value", "actors", "model_config"} - set(state))
    if missing:
        raise KeyError(f"{ckpt_path}: not an NF-IQL checkpoint (no {missing}); "
                       f"it holds {sorted(state)}")
    for n in actors:
        if n not in state["actors"]:
            raise KeyError(f"{ckpt_path}: no actor {n!r}; it holds {sorted(state['actors'])}")
    saved = state["model_config"]
    check_model_config({**saved, "actors": {n: saved["actors"][n] for n in actors}},
                       {**critic_config(critics, value),
                        "actors": {n: policy_config(m) for n, m in actors.items()}}, ckpt_path)
    target = copy.deepcopy(critics).requires_grad_(False)
    try:
        critics.load_state_dict(state["critics"])
        value.load_state_dict(state["value"])
        target.load_state_dict(state["target"])
        for n, model in actors.items():
            model.load_state_dict(state["actors"][n])
    except RuntimeError as e:
        raise ValueError(f"{ckpt_path}: the weights do not fit these networks: "
                         f"{load_error(e)}") from None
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
    """V_tau(c) for several tau at once: eq. 11 on frozen (c, Q-bar) pairs, one output per tau.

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
