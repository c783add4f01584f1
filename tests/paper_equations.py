"""The paper's numbered equations that this project keeps, by the paper's own numbers.

RoMAN-Flow numbers 21 equations: 1-17 in the method section, 18-21 in the appendix on reward
relabeling (HUBL). Per number: the paper's label (None where the paper gives the equation no
label), a one-line description, keywords and the package functions that implement it.

Keywords are what a sentence about the equation names: words, formula pieces (as written in
the package's docstrings and in the notebooks' LaTeX) and the implementing functions' names.
They are matched case-insensitively as substrings after whitespace is collapsed, so keep each
one specific to its equation: a keyword shared with a neighbour cannot catch a citation off by
one towards that neighbour. test_equation_numbers.py reads this table.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Equation:
    label: str | None
    description: str
    keywords: tuple[str, ...]
    implementers: tuple[str, ...]  # dotted paths: module.function or module.Class.method


EQUATIONS: dict[int, Equation] = {
    1: Equation(
        "eq:chunk_dataset",
        "the chunk dataset D_H of overlapping H-step windows (c_t, a_t, r_t, c_{t+H})",
        ("D_H", "chunk dataset", "window", "ChunkDataset", "\\mathcal D_H"),
        ("romanflow_lite.chunks.ChunkDataset",)),
    2: Equation(
        "eq:ar_nf_blocks",
        "the flow blocks: h^0 = a, h^l = f_l(h^{l-1}; C), z = h^L",
        ("block", "f_l(", "z = h^L", "h^{(l)}", "a -> z"),
        ("romanflow_lite.flow.ARFlow.forward",)),
    3: Equation(
        "eq:ar_nf_parameters",
        "each block's shift and log-scale (mu_j, s_j) = T_l(C, h^{l-1}_{<j}), prefix-causal",
        ("T_l(", "(mu", "\\mu_j", "affine param", "parameters", "prefix-causal"),
        ("romanflow_lite.flow.ARBlock.affine_params",)),
    4: Equation(
        "eq:ar_nf_affine",
        "the affine map h^l_j = (h^{l-1}_j - mu_j) * exp(-s_j)",
        ("affine", "exp(-s", "e^{-\\mathbf s", "- mu"),
        ("romanflow_lite.flow.ARBlock.forward",)),
    5: Equation(
        "eq:ar_nf_likelihood",
        "the exact log-likelihood log pi(a | c) = log N(z; 0, I) - sum of the log-scales",
        ("log pi(a", "\\log\\pi", "likelihood", "log_prob", "log N(z"),
        ("romanflow_lite.flow.ARFlow.forward", "romanflow_lite.flow.ARFlow.log_prob")),
    6: Equation(
        "eq:ar_nf_il",
        "the imitation loss L_IL = -E_{D_H}[log pi(a | c)]",
        ("L_IL", "NLL", "NLLLearner", "negative log-likelihood", "imitation", "log-likelihood",
         "likelihood training", "IL flow", "il_flow"),
        ("romanflow_lite.il.NLLLearner", "romanflow_lite.il.NLLLearner.update",
         "romanflow_lite.trainer.nll_per_dim")),
    7: Equation(
        "eq:ar_nf_inverse",
        "sampling: a = F^{-1}(z; C) = f_1^{-1} o ... o f_L^{-1}(z), sequential per position",
        ("inverse", "^{-1}", "sample", "sampling", "sampled"),
        ("romanflow_lite.flow.ARFlow.inverse", "romanflow_lite.flow.ARFlow.sample")),
    8: Equation(
        "eq:prefix_td_target",
        "the TD target of each action prefix j: y_j = sum_{i<=j} gamma^i r_{t+i} "
        "+ gamma^{j+1} sg[V(c_{t+j+1})]",
        ("prefix target", "prefix_targets", "TD target", "targets", "y_j", "y_{t,j}", "y_k",
         "bootstrap"),
        ("romanflow_lite.nfiql.prefix_targets", "romanflow_lite.hubl.hubl_prefix_targets",
         "romanflow_lite.offline_rl.NFIQL.critic_step")),
    9: Equation(
        "eq:prefix_critic_loss",
        "the critic loss L_Q = E[1/(MH) sum_m sum_j (Q_m^(j)(c, a_{t:t+j}) - y_j)^2]",
        ("critic loss", "critic_loss", "L_Q", "squared error", "regress"),
        ("romanflow_lite.nfiql.critic_loss", "romanflow_lite.offline_rl.NFIQL.critic_step")),
    10: Equation(
        "eq:chunk_q_aggregation",
        "the chunk value Q-bar = 1/(MH) sum_m sum_j of the target critics' prefix values",
        ("Q-bar", "chunk_q", "\\bar Q", "mean over prefixes", "target critic"),
        ("romanflow_lite.nfiql.chunk_q", "romanflow_lite.offline_rl.NFIQL.value_step")),
    11: Equation(
        "eq:iql_value_loss",
        "the expectile value loss L_V = E[rho_tau(sg[Q-bar] - V(c))], "
        "rho_tau(u) = |tau - 1[u < 0]| u^2",
        ("expectile", "rho_tau", "\\rho_\\tau", "L_V", "V_tau", "V_\\tau"),
        ("romanflow_lite.nfiql.expectile_loss", "romanflow_lite.offline_rl.NFIQL.value_step",
         "romanflow_lite.offline_rl.fit_expectiles")),
    12: Equation(
        "eq:iql_advantage",
        "the advantage A = Q-bar - V(c) and its weight w = exp(beta A) (clipped here)",
        ("advantage", "A = Q-bar - V", "A_t", "w_t", "exp(beta A", "e^{\\beta A", "weight",
         "beta", "std(A)", "adv"),
        ("romanflow_lite.nfiql.advantage_weights", "romanflow_lite.nfiql.weight_summary",
         "romanflow_lite.offline_rl.NFIQL.advantages",
         "romanflow_lite.offline_rl.NFIQL.actor_step")),
    13: Equation(
        "eq:nf_iql_policy",
        "the NF-IQL policy loss L_pi = -E[sg[w] log pi(a | c)], the advantage-weighted NLL",
        ("weighted NLL", "weighted_nll", "L_pi", "\\mathcal L_\\pi", "weighted likelihood",
         "actor loss", "advantage-weighted", "update pi_theta"),
        ("romanflow_lite.nfiql.weighted_nll", "romanflow_lite.offline_rl.NFIQL.actor_step")),
    14: Equation(
        "eq:student_reverse_trajectory",
        "the one-step student (u^(1), ..., u^(L), a-hat) = g_psi(z; C)",
        ("g_psi", "g_\\psi", "student", "read-out", "reads out"),
        ("romanflow_lite.student.OneStepStudent.forward",)),
    15: Equation(
        "eq:data_distillation",
        "the data-branch loss L_data = lambda_s / L sum_r ||u^(r) - h^(L-r)||^2 "
        "+ lambda_a ||a-hat - a||^2 on the teacher's states of a noised dataset chunk",
        ("L_data", "\\mathcal L_\\text{data}", "alignment", "lambda_s", "lambda_a",
         "trajectory_loss", "data_trajectory", "data branch", "data:", "reconstruction",
         "per-stage", "u^(r)", "u^{(r)}"),
        ("romanflow_lite.distill.data_trajectory", "romanflow_lite.distill.trajectory_loss",
         "romanflow_lite.distill.Distiller.branch", "romanflow_lite.distill.Distiller.update")),
    16: Equation(
        "eq:prior_teacher_trajectory",
        "a prior sample z^p ~ N(0, I) and its teacher trajectory (a^p, h^p) = F_theta*^{-1}(z^p; C)",
        ("z^p", "prior_trajectory", "prior", "a^p"),
        ("romanflow_lite.distill.prior_trajectory", "romanflow_lite.distill.Distiller.update")),
    17: Equation(
        "eq:distillation_objective",
        "the distillation objective L_distill = L_data + lambda_p L_prior",
        ("L_distill", "\\mathcal L_\\text{distill}", "distill_objective", "lambda_p",
         "objective", "Adam"),
        ("romanflow_lite.distill.distill_objective", "romanflow_lite.distill.Distiller",
         "romanflow_lite.distill.Distiller.update")),
    18: Equation(
        None,
        "HUBL's Monte Carlo return G_t = r_t + gamma_t G_{t+1} with gamma_t = gamma (1 - d_t)",
        ("Monte Carlo", "mc_return", "return G", "G_t =", "G_{n,t} ="),
        ("romanflow_lite.hubl.mc_returns",)),
    19: Equation(
        None,
        "HUBL's trajectory score s_n = 1/T_n sum_t G_{n,t}, the mean Monte Carlo return",
        ("score", "s_n ="),
        ("romanflow_lite.hubl.trajectory_scores",)),
    20: Equation(
        None,
        "HUBL's mixing coefficient lambda_n = alpha/N sum_m 1[s_m <= s_n], from the score's rank",
        ("rank", "lambda_n ="),
        ("romanflow_lite.hubl.rank_lambdas",)),
    21: Equation(
        "eq:hubl_relabel",
        "HUBL's relabeled reward and discount r~ = r + gamma_t lambda_n G_{t+1}, "
        "gamma~ = gamma_t (1 - lambda_n)",
        ("relabel", "relabeled", "relabeling", "r~", "gamma~", "\\tilde r", "\\tilde\\gamma"),
        ("romanflow_lite.hubl.relabel",)),
}

# Stage spans: a range over a whole stage is cited where a sentence is about the stage, not
# one equation of it; it needs one of the stage's keywords instead of each equation's.
STAGES: dict[tuple[int, int], tuple[str, ...]] = {
    (2, 5): ("AR-NF", "flow"),
    (8, 13): ("NF-IQL", "NFIQL", "IQL"),
    (14, 17): ("distill", "one-step student"),
    (18, 21): ("HUBL",),
}
