"""Loss factories: pure functions of explicit arguments (params, batch, key).

Each loss returns ``(loss, metrics)``; metrics are scalars with namespaced keys.
Equations refer to PAPER.md (AC3): critic = intra-chunk n-step TD with twin-min targets and TD3
smoothing; actor = success-masked λ_BC·BC + λ_Q·(−min Q); goal net = triplet loss.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from ac3_jax import targets
from ac3_jax.config import AgentConfig

ActorApply = Callable  # (params, obs) -> [N, C, A]
CriticApply = Callable  # (params, obs, actions) -> [2, N]


def _masked_mean(x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    m = mask.astype(jnp.float32)
    count = m.sum()
    return (x * m).sum() / jnp.maximum(count, 1.0), count


def critic_target(critic_apply: CriticApply, target_params, next_a: jax.Array, batch, key,
                  cfg: AgentConfig) -> jax.Array:
    """y_t = Σ_{k<n'} γ^k r'_{t+k} + γ^{n'}·[no termination]·min_i Q_φ'i(s_{t+n'}, π(s_{t+n'}) + ε),
    ε = clip(N(0, σ), −c, c) (TD3 smoothing). ``next_a`` = π(s_{t+n'}) [N, C, A]. Returns y [N]
    (no gradient)."""
    next_a = smoothed_target_actions(next_a, key, cfg)
    next_q = critic_apply(target_params, batch.next_obs, next_a).min(axis=0)  # [N]
    return target_from_next_q(next_q, batch, cfg)


def smoothed_target_actions(next_a: jax.Array, key, cfg: AgentConfig) -> jax.Array:
    """clip(π(s_{t+n'}) + ε, −1, 1) with ε = clip(N(0, σ), −c, c), gradient stopped."""
    noise = jnp.clip(
        cfg.target_noise * jax.random.normal(key, next_a.shape),
        -cfg.target_noise_clip,
        cfg.target_noise_clip,
    )
    return jnp.clip(jax.lax.stop_gradient(next_a) + noise, -1.0, 1.0)


def target_from_next_q(next_q: jax.Array, batch, cfg: AgentConfig) -> jax.Array:
    """y [N] (no gradient) from the twin-min target Q at s_{t+n'} [N] and the batch's rewards."""
    rewards = targets.shaped_rewards(batch.rewards, batch.intrinsic, batch.terminated)
    ret = targets.nstep_return(rewards, batch.mask, cfg.gamma)
    disc = targets.bootstrap_discount(batch.n_eff, batch.bootstrap, cfg.gamma)
    return jax.lax.stop_gradient(targets.td_target(ret, disc, next_q))


def td_loss(q: jax.Array, y: jax.Array, valid: jax.Array) -> tuple[jax.Array, dict]:
    """Σ_i mean_valid (Q_i − y)² for the twin Q [2, N] against targets y [N]."""
    td = q - y[None]
    loss, _ = _masked_mean((td**2).sum(0), valid)
    metrics = {
        "critic/loss": loss,
        "critic/q_mean": _masked_mean(q.mean(0), valid)[0],
        "critic/target_q_mean": _masked_mean(y, valid)[0],
        "critic/target_q_max": jnp.where(valid, y, -jnp.inf).max(),
        "critic/td_abs": _masked_mean(jnp.abs(td).mean(0), valid)[0],
    }
    return loss, metrics


def make_critic_loss(actor_apply: ActorApply, critic_apply: CriticApply, cfg: AgentConfig):
    """L(φ) = Σ_i E[(Q_φi(s_t, A_t^exp) − y_t)²] with y_t of ``critic_target``."""

    def loss_fn(critic_params, target_params, actor_params, batch, key):
        next_a = actor_apply(actor_params, batch.next_obs)
        y = critic_target(critic_apply, target_params, next_a, batch, key, cfg)
        q = critic_apply(critic_params, batch.obs, batch.actions)  # [2, N]
        return td_loss(q, y, batch.valid)

    return loss_fn


def actor_mask(batch, cfg: AgentConfig) -> jax.Array:
    """m = success flag ∧ valid (or valid alone when ``cfg.actor_on_all``)."""
    return batch.valid if cfg.actor_on_all else jnp.logical_and(batch.valid, batch.success)


def _has_q_term(lam_q) -> bool:
    """Whether λ_Q adds a Q term: a Python number when > 0; a traced (array) λ_Q always."""
    return not isinstance(lam_q, (int, float)) or lam_q > 0


def ascend(q_fn: Callable, chunk: jax.Array, steps: int, eta: float | jax.Array) -> jax.Array:
    """``chunk`` [N, C, A] after ``steps`` steps of normalised ascent on min_i Q_i:
    A <- clip(A + eta · g / rms(g), −1, 1), g = ∂ min_i q_fn(A)_i / ∂A per sample, rms over the
    chunk's C·A entries. ``q_fn``: chunks [N, C, A] → twin Q [2, N] (the states fixed inside);
    ``eta`` may be traced. The result carries no gradient to ``q_fn``'s parameters or ``chunk``."""
    def min_q(a):  # samples are independent: the grad of the sum is each sample's grad
        return q_fn(a).min(0).sum()

    def step(a, _):
        g = jax.grad(min_q)(a)
        rms = jnp.sqrt(jnp.mean(g**2, axis=(-2, -1), keepdims=True)) + 1e-12
        return jnp.clip(a + eta * g / rms, -1.0, 1.0), None

    out, _ = jax.lax.scan(step, jax.lax.stop_gradient(chunk), None, length=int(steps))
    return jax.lax.stop_gradient(out)


def distill_target(q_fn: Callable, pred: jax.Array, cfg: AgentConfig) -> jax.Array | None:
    """The ascent-distillation target sg(ascend^K(π(s))) [N, C, A] for the actor's chunks
    ``pred`` (K = cfg.distill_ascent_steps; None when K = 0). ``q_fn`` as in ``ascend``."""
    if cfg.distill_ascent_steps <= 0:
        return None
    return ascend(q_fn, pred, cfg.distill_ascent_steps, cfg.distill_ascent_eta)


def _chunk_sq(x: jax.Array, cfg: AgentConfig, steps: jax.Array | None = None) -> jax.Array:
    """Per-sample squared norm over the chunk [N, C, A] → [N], reduced as cfg.bc_reduction.
    ``steps`` (bool [N, C]): only those chunk steps count; 'mean' still divides by C·A, so each
    counted entry weighs what it weighs in a full chunk."""
    sq = x**2
    if steps is not None:
        sq = jnp.where(steps[:, :, None], sq, 0.0)
    return sq.sum((1, 2)) if cfg.bc_reduction == "sum" else sq.mean((1, 2))


def actor_objective(pred: jax.Array, q_pi: jax.Array | None, batch, cfg: AgentConfig,
                    lam_q: float | jax.Array, target: jax.Array | None = None
                    ) -> tuple[jax.Array, dict]:
    """λ_BC·(1/B_succ)Σ m‖π(s) − A^exp‖² − λ_Q·(1/B_succ)Σ m·q_pi, for chunks ``pred`` [N, C, A]
    and q_pi = min_i Q_φi(s, π(s)) [N] (None: no Q term). ``lam_q``: a number, or a traced
    scalar (runs of one vmapped program that differ in agent.lambda_q). ``cfg.q_on_all``: the Q
    term's mean runs over every valid sample instead (m → valid). ``target`` (the ascent
    distillation's sg(ascend^K(π(s))), ``distill_target``): adds λ_A·(1/B_m)Σ m‖π(s) − target‖²
    over the Q term's mask."""
    bc = _chunk_sq(pred - batch.actions, cfg, batch.chunk_valid if cfg.bc_past_end == "mask" else None)
    mask = actor_mask(batch, cfg)
    bc_loss, count = _masked_mean(bc, mask)
    loss = cfg.lambda_bc * bc_loss
    metrics = {"actor/bc_loss": bc_loss, "actor/b_succ": count}
    q_mask = batch.valid if cfg.q_on_all else mask  # the Q term's (and the distillation's) mask
    if target is not None:
        d_loss, _ = _masked_mean(_chunk_sq(pred - jax.lax.stop_gradient(target), cfg), q_mask)
        loss = loss + cfg.lambda_distill * d_loss
        metrics["actor/distill_loss"] = d_loss
        # how far the ascent moved the chunk: rms over its entries, mean over the mask
        shift = jnp.sqrt(jnp.mean(jax.lax.stop_gradient(target - pred) ** 2, axis=(1, 2)))
        metrics["actor/distill_shift"] = _masked_mean(shift, q_mask)[0]
    if q_pi is not None and _has_q_term(lam_q):
        q_loss, q_count = _masked_mean(-q_pi, q_mask)
        loss = loss + lam_q * q_loss
        if cfg.q_on_all:
            metrics["actor/q_count"] = q_count
        metrics["actor/q_pi"] = -q_loss
    metrics["actor/loss"] = loss
    return loss, metrics


def make_actor_loss(actor_apply: ActorApply, critic_apply: CriticApply | None, cfg: AgentConfig,
                    lambda_q: float | None = None):
    """L(θ) = λ_BC·(1/B_succ)Σ m‖π(s) − A^exp‖² − λ_Q·(1/B_succ)Σ m·min_i Q_φi(s, π(s))
    (+ the ascent distillation of ``actor_objective`` when cfg.distill_ascent_steps > 0).

    With B_succ = 0 the loss and its gradient are exactly zero (the sums are divided by
    max(B_succ, 1)). ``critic_apply=None`` (chunk-wise BC) drops the Q term. The returned
    ``loss_fn(actor, critic, batch, lam_q=None)`` takes an optional traced λ_Q in place of the
    static one."""
    static_lam = cfg.lambda_q if lambda_q is None else lambda_q

    def loss_fn(actor_params, critic_params, batch, lam_q=None):
        lam = static_lam if lam_q is None or critic_apply is None else lam_q
        pred = actor_apply(actor_params, batch.obs)  # [N, C, A]
        q_pi = target = None
        if critic_apply is not None and _has_q_term(lam):
            q_pi = critic_apply(critic_params, batch.obs, pred).min(axis=0)
        if critic_apply is not None:
            target = distill_target(lambda a: critic_apply(critic_params, batch.obs, a), pred, cfg)
        return actor_objective(pred, q_pi, batch, cfg, lam, target)

    return loss_fn


def triplet_loss(anchor: jax.Array, pos: jax.Array, neg: jax.Array, margin: float) -> jax.Array:
    """mean max(‖G(s_q) − G(s_p)‖² − ‖G(s_q) − G(s_n)‖² + m, 0). Inputs [M, D]."""
    d_pos = ((anchor - pos) ** 2).sum(-1)
    d_neg = ((anchor - neg) ** 2).sum(-1)
    return jnp.maximum(d_pos - d_neg + margin, 0.0).mean()
