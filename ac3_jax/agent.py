"""The AC3 agent: networks, parameter/optimiser state, one gradient update, acting.

``Agent`` is a small static object (modules, optimisers, config) whose methods are pure functions
of pytrees; it is closed over by the jitted iteration in ``train.py``. All learnable state lives in
``AgentState`` (a frozen pytree).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from ac3_jax import losses, networks, streams
from ac3_jax.config import AgentConfig, NetworkConfig

Obs = dict[str, jax.Array]


@struct.dataclass
class ObsNorm:
    """Fixed per-key normalisation of float vector observations (from demo statistics)."""

    mean: dict[str, jax.Array]
    std: dict[str, jax.Array]

    def __call__(self, obs: Obs) -> Obs:
        out = dict(obs)
        for k in self.mean:
            out[k] = (obs[k].astype(jnp.float32) - self.mean[k]) / self.std[k]
        return out


def obs_norm_from_demos(obs: Obs, valid: jax.Array, keys: tuple[str, ...]) -> ObsNorm:
    """obs: dict [M, d] of demo states, valid: bool [M]. std floored at 1e-2 (constant features)."""
    w = valid.astype(jnp.float32)[:, None]
    mean, std = {}, {}
    for k in keys:
        x = obs[k].astype(jnp.float32)
        mu = (x * w).sum(0) / w.sum()
        var = (((x - mu) ** 2) * w).sum(0) / w.sum()
        mean[k], std[k] = mu, jnp.maximum(jnp.sqrt(var), 1e-2)
    return ObsNorm(mean=mean, std=std)


@struct.dataclass
class ActionNorm:
    """Per-dimension affine map between the agent's action space and the env's, both [-1, 1]:
    ``a_env = clip(mid + half * a_agent, -1, 1)``. The actor's tanh head, the BC and TD losses,
    exploration and target noise, the replay buffer and the temporal ensemble all work in the
    agent's space; only ``env.step`` sees ``to_env``. The identity (mid 0, half 1) is the env's
    own normalisation.

    Why: our arm actions are joint targets normalised over the full joint range, and the
    scripted demos use 2-10 % of it per dimension, so a BC error that the loss cannot resolve
    is several cm at the gripper (experiments/diagnostics/saucepan_bc.md). Rescaling by the
    demos' range, as robobase does for BiGym (CQN-AS), gives the actor the demos' resolution."""

    mid: jax.Array  # f32 [A]
    half: jax.Array  # f32 [A]

    def to_env(self, a: jax.Array) -> jax.Array:
        return jnp.clip(self.mid + self.half * a, -1.0, 1.0)

    def to_agent(self, a: jax.Array) -> jax.Array:
        return (a - self.mid) / self.half

    @classmethod
    def identity(cls, action_size: int) -> "ActionNorm":
        return cls(mid=jnp.zeros((action_size,), jnp.float32),
                   half=jnp.ones((action_size,), jnp.float32))


def action_norm_from_demos(actions: jax.Array, valid: jax.Array, margin: float,
                           min_half: float = 1e-2) -> ActionNorm:
    """actions: f32 [M, A] env-space demo actions, valid: bool [M]. Each dimension's demo
    [min, max] widened by ``margin`` of its span (half of it on each side), cut to the env's
    [-1, 1], maps to the agent's [-1, 1]; ``half`` is floored at ``min_half`` so that a dimension
    the demos never move stays reachable (and the map invertible)."""
    a = jnp.asarray(actions, jnp.float32)
    v = jnp.asarray(valid, bool)[:, None]
    lo = jnp.where(v, a, jnp.inf).min(0)
    hi = jnp.where(v, a, -jnp.inf).max(0)
    pad = 0.5 * margin * (hi - lo)
    lo, hi = jnp.maximum(lo - pad, -1.0), jnp.minimum(hi + pad, 1.0)
    return ActionNorm(mid=0.5 * (hi + lo), half=jnp.maximum(0.5 * (hi - lo), min_half))


@struct.dataclass
class AgentState:
    actor: Any
    critic: Any
    critic_target: Any
    actor_opt: Any
    critic_opt: Any
    updates: jax.Array  # int32 []


class Agent:
    def __init__(
        self,
        action_size: int,
        obs_kind: str,
        state_keys: tuple[str, ...],
        agent_cfg: AgentConfig,
        net_cfg: NetworkConfig,
        use_critic: bool = True,
    ):
        self.cfg = agent_cfg
        self.net_cfg = net_cfg
        self.action_size = action_size
        self.obs_kind = obs_kind
        self.use_critic = use_critic
        C, H = agent_cfg.chunk_len, net_cfg.hidden
        dt = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[net_cfg.dtype]

        def enc(param_rows: int = 0):
            return networks.make_encoder(obs_kind, H, net_cfg.feature_dim, state_keys, dt,
                                         net_cfg.view_towers, param_rows, net_cfg.conv_padding,
                                         net_cfg.pad_input_channels, net_cfg.vmapped_convs)

        if net_cfg.encoder_sharing not in networks.ENCODER_SHARING:
            raise ValueError(f"network.encoder_sharing must be one of {networks.ENCODER_SHARING}, "
                             f"got {net_cfg.encoder_sharing!r}")
        # One encoder for all networks (AC3 only; see NetworkConfig.encoder_sharing). Its
        # parameters are the actor's "encoder" subtree, so acting is the plain actor.
        self.shared_encoder = use_critic and net_cfg.encoder_sharing in ("critic", "joint")
        self.actor_net = networks.ChunkActor(enc(), action_size, C, H, net_cfg.gru, dt, net_cfg.gru_impl,
                                             net_cfg.ln_impl)
        self.encoder_net = enc()
        self.actor_trunk_net = networks.ChunkActor(networks.PassFeatures(), action_size, C, H,
                                                   net_cfg.gru, dt, net_cfg.gru_impl, net_cfg.ln_impl)
        def twin_critic(param_rows: int = 0):
            """The twin critics; ``param_rows`` > 0: the "rows" joint pass's form (same
            parameters; their gradients count the first param_rows rows only)."""
            def critic():
                e = networks.PassFeatures() if self.shared_encoder else enc(param_rows)
                return networks.ChunkCritic(e, C, H, net_cfg.gru, dt, net_cfg.gru_impl, net_cfg.ln_impl,
                                            param_rows)
            return networks.TwinCritic(critic)

        self._twin_critic = twin_critic
        self.critic_net = twin_critic()
        self.goal_net = networks.GoalNet(enc(), net_cfg.goal_dim, net_cfg.goal_latent == "unit")

        def opt(lr):
            parts = [optax.clip_by_global_norm(agent_cfg.max_grad_norm)] if agent_cfg.max_grad_norm > 0 else []
            tx = optax.chain(*parts, optax.adamw(lr, weight_decay=agent_cfg.weight_decay))
            return optax.flatten(tx) if agent_cfg.flat_optimizer else tx

        self.actor_tx = opt(agent_cfg.actor_lr)
        self.critic_tx = opt(agent_cfg.critic_lr)
        self._critic_loss = losses.make_critic_loss(self.actor_apply, self.critic_apply, agent_cfg)
        self._actor_loss = losses.make_actor_loss(
            self.actor_apply, self.critic_apply if use_critic else None, agent_cfg,
            lambda_q=None if use_critic else 0.0,
        )
        self._init_jit = jax.jit(self.init_params)  # traced on the first init
        if (agent_cfg.side_streams and jax.default_backend() == "gpu"
                and "xla_gpu_experimental_stream_annotation" not in os.environ.get("XLA_FLAGS", "")):
            print(f"agent.side_streams: XLA_FLAGS lacks {streams.XLA_FLAG}, so XLA runs the "
                  "update on one stream (set it before jax starts)")

    # ---- apply functions (obs already normalised) -------------------------------------------
    def actor_apply(self, params, obs: Obs) -> jax.Array:
        return self.actor_net.apply({"params": params}, obs)

    def critic_apply(self, params, obs: Obs, actions: jax.Array) -> jax.Array:
        """Twin Q [2, N]. ``params``: ``critic_view(state)`` (with a shared encoder the critic
        trunk and the encoder's parameters together; else the critic's own)."""
        if self.shared_encoder:
            return self.critic_feat_apply(params["critic"], self.encode(params["encoder"], obs), actions)
        return self.critic_net.apply({"params": params}, obs, actions)

    def critic_view(self, state: AgentState, target: bool = False):
        """The parameters ``critic_apply`` takes for the online (or target) twin critics."""
        critic = state.critic_target if target else state.critic
        return {"critic": critic, "encoder": state.actor["encoder"]} if self.shared_encoder else critic

    # ---- shared-encoder pieces (network.encoder_sharing = "critic" or "joint") ----------------
    def encode(self, enc_params, obs: Obs) -> jax.Array:
        """The encoder alone on the actor's "encoder" parameters: features [N, F]."""
        return self.encoder_net.apply({"params": enc_params}, obs)

    def actor_trunk_apply(self, trunk_params, feat: jax.Array) -> jax.Array:
        """The actor after its encoder: chunks [N, C, A] from features. ``trunk_params``: the
        actor's parameters without "encoder"."""
        return self.actor_trunk_net.apply({"params": trunk_params}, {"feature": feat})

    def critic_feat_apply(self, params, feat: jax.Array, actions: jax.Array) -> jax.Array:
        """Shared-encoder twin critics on features: Q [2, N]."""
        return self.critic_net.apply({"params": params}, {"feature": feat}, actions)

    # ---- state -------------------------------------------------------------------------------
    def init_params(self, key: jax.Array, example_obs: Obs):
        """(actor, critic) parameters. ``init`` runs it as one jitted program: op by op, a fresh
        process spent ~10 s of the smoke trainer's ~20-s set-up on the 2-core CPU dispatching the
        initialisers' hundreds of small ops one at a time (the unrolled GRUs, QR for the
        orthogonal kernels); jitted the program compiles in about half that, and a test
        session's XLA cache (tests/conftest.py) loads it for every later agent of that shape."""
        k_a, k_c = jax.random.split(key)
        actor = self.actor_net.init(k_a, example_obs)["params"]
        dummy = jnp.zeros((1, self.cfg.chunk_len, self.action_size), jnp.float32)
        if self.shared_encoder:
            feat = self.encode(actor["encoder"], example_obs)
            critic = self.critic_net.init(k_c, {"feature": feat}, dummy)["params"]
        elif self.use_critic:
            critic = self.critic_net.init(k_c, example_obs, dummy)["params"]
        else:
            critic = {}
        return actor, critic

    def init(self, key: jax.Array, example_obs: Obs, params=None) -> AgentState:
        """The agent's state; ``params``: (actor, critic) from ``init_params`` if already made."""
        actor, critic = self._init_jit(key, example_obs) if params is None else params
        return AgentState(
            actor=actor,
            critic=critic,
            critic_target=jax.tree.map(jnp.copy, critic),
            actor_opt=self.actor_tx.init(actor),
            critic_opt=self.critic_tx.init(critic) if self.use_critic else (),
            updates=jnp.zeros((), jnp.int32),
        )

    # ---- one update --------------------------------------------------------------------------
    def update(self, state: AgentState, batch, key: jax.Array,
               actor_batch=None, lambda_q: jax.Array | None = None) -> tuple[AgentState, dict]:
        """One gradient step of critic and actor, then the soft target update. ``batch`` has
        normalised observations; ``actor_batch`` (same structure, optional) is the actor's own
        batch (``cfg.actor_batch == 'success'``), else the actor uses ``batch``.
        ``cfg.fused_update`` picks the fused (simultaneous) or the sequential (critic first)
        form; both compute the same losses. ``lambda_q``: a traced λ_Q in place of
        ``cfg.lambda_q`` (runs of one vmapped program that differ in it); None: the config's."""
        if self.shared_encoder and not self.cfg.fused_update:
            raise ValueError(f"network.encoder_sharing={self.net_cfg.encoder_sharing!r} needs "
                             "agent.fused_update=True")
        if self.use_critic and self.cfg.fused_update:
            return self._update_fused(state, batch, key, actor_batch, lambda_q)
        return self._update_sequential(state, batch, key, actor_batch, lambda_q)

    def fused_grads(self, state: AgentState, batch, key: jax.Array, actor_batch=None,
                    lambda_q: jax.Array | None = None):
        """Gradients of the fused update: (critic grads, actor grads, metrics).

        1. π on [s; s'] in one actor forward (both use the current actor; only the s half
           receives a cotangent), or two with ``cfg.next_action_pass = "separate"``.
        2. y from the target twin critics at (s', π(s') + ε).
        3. One forward/backward of the twin critics stacked with a stop-gradient copy of
           themselves: copy 0 scores the executed chunk (TD loss, parameter gradients), copy 1
           scores π(s) (actor's Q term: gradients reach π(s) only).
        With ``cfg.target_in_joint_pass`` step 2 is copy 2 of step 3's pass (the target twins,
        gradient stopped), so the target costs no chained GRU forward of its own. With
        ``cfg.split_critic_pass`` step 3's copies are two passes: step 2 and the TD pass as one
        function (side stream 1 under ``cfg.side_streams``), the Q pass on the main stream."""
        if self.shared_encoder:
            return self._fused_grads_shared(state, batch, key, actor_batch, lambda_q)
        cfg = self.cfg
        lam_q = cfg.lambda_q if lambda_q is None else lambda_q
        ab = batch if actor_batch is None else actor_batch
        sg = jax.lax.stop_gradient
        pred, next_a, actor_pull = self._actor_rows(self.actor_apply, state.actor, ab.obs, batch.next_obs)
        merged = cfg.target_in_joint_pass
        if merged:  # the target twins become copy 2 of the joint pass
            next_a = losses.smoothed_target_actions(next_a, key, cfg)
        elif not cfg.split_critic_pass:  # split: the TD side computes y itself
            def target_fn(tp, na, b, k):
                return losses.critic_target(self.critic_apply, tp, na, b, k, cfg)

            y = self._side(target_fn, 1)(state.critic_target, next_a, batch, key)
        target = losses.distill_target(lambda a: self.critic_apply(state.critic, ab.obs, a), pred, cfg)
        if cfg.split_critic_pass:
            def td_grads(cp, tp, na, b, k):
                y = losses.critic_target(self.critic_apply, tp, na, b, k, cfg)
                return jax.value_and_grad(
                    lambda p: losses.td_loss(self.critic_apply(p, b.obs, b.actions), y, b.valid),
                    has_aux=True)(cp)

            (_, m_c), g_c = self._side(td_grads, 1)(state.critic, state.critic_target, next_a, batch, key)
            g_pred, m_a = self._actor_q_grad(
                lambda cp, a: self.critic_apply(cp, ab.obs, a), state, pred, ab, lam_q, target)
            (g_a,) = actor_pull(g_pred)
            return g_c, g_a, {**m_c, **m_a}

        if self._rows_pass():
            g_c, g_pred, m_c, m_a = self._joint_rows(
                state, batch, ab, pred, batch.obs, ab.obs, y, lam_q, target)[:4]
            (g_a,) = actor_pull(g_pred)
            return g_c, g_a, {**m_c, **m_a}

        def joint(critic_params, pred):
            stacked = self._joint_critics(critic_params, state, merged)
            acts = jnp.stack([batch.actions, pred, next_a] if merged else [batch.actions, pred])
            if actor_batch is None and not merged:  # both copies score the same states
                q = jax.vmap(self.critic_apply, in_axes=(0, None, 0))(stacked, batch.obs, acts)
            else:
                obs = [batch.obs, ab.obs, batch.next_obs] if merged else [batch.obs, ab.obs]
                obs_k = jax.tree.map(lambda *o: jnp.stack(o), *obs)
                q = jax.vmap(self.critic_apply)(stacked, obs_k, acts)  # [copies, 2 twins, N]
            y_ = losses.target_from_next_q(sg(q[2]).min(0), batch, cfg) if merged else y
            l_c, m_c = losses.td_loss(q[0], y_, batch.valid)
            l_a, m_a = losses.actor_objective(pred, q[1].min(0), ab, cfg, lam_q, target)
            return l_c + l_a, {**m_c, **m_a}

        (_, metrics), (g_c, g_pred) = jax.value_and_grad(joint, argnums=(0, 1), has_aux=True)(
            state.critic, pred
        )
        (g_a,) = actor_pull(g_pred)
        return g_c, g_a, metrics

    def _actor_rows(self, apply, params, x, x_next, diff_input: bool = False):
        """(π(s), π(s_{t+n}), pull): ``apply(params, x)`` at x (the s rows) and at x_next, and
        ``pull(g)``, the vector-Jacobian product of π(s) at the cotangent g: a tuple of the
        gradients for ``params`` (and for ``x`` with ``diff_input``: the shared encoder's
        features). π(s_{t+n}) gets none. ``cfg.next_action_pass``: "joint" runs one forward on
        the rows [x; x_next], whose backward then carries zeros for the x_next rows;
        "separate" runs two, with a backward on the x rows only."""
        primals = (params, x) if diff_input else (params,)
        rows = lambda a: a[1] if diff_input else x
        if self.cfg.next_action_pass == "separate":
            pred, vjp = jax.vjp(lambda *a: apply(a[0], rows(a)), *primals)
            return pred, apply(jax.lax.stop_gradient(params), x_next), vjp
        n = jax.tree.leaves(x)[0].shape[0]
        cat = lambda a, b: jnp.concatenate([a, b])
        pred_all, vjp = jax.vjp(lambda *a: apply(a[0], jax.tree.map(cat, rows(a), x_next)), *primals)
        pred, next_a = pred_all[:n], pred_all[n:]
        return pred, next_a, lambda g: vjp(cat(g, jnp.zeros_like(next_a)))

    def _fused_grads_shared(self, state: AgentState, batch, key: jax.Array, actor_batch=None,
                            lambda_q: jax.Array | None = None):
        """``fused_grads`` with one shared encoder E (parameters: the actor's "encoder").

        ``encoder_sharing = "critic"``: the TD loss alone trains E: its features of the critic
        batch's s_t are the only ones with a backward pass. E's features of the actor batch's
        s_t and of s_{t+n} are computed forward only and enter the actor trunk, the actor's Q
        term and the target critics with the gradient stopped. The actor's gradient is
        returned as one tree: the trunk's from the actor loss, "encoder" from the TD loss (both
        applied by the actor's optimiser).
        ``"joint"``: the same, and E's features of the actor batch's s_t also carry the actor
        loss's gradient through the trunk (the critics still read them gradient-stopped), so
        "encoder" is the sum of the TD and the actor loss's gradients."""
        cfg = self.cfg
        lam_q = cfg.lambda_q if lambda_q is None else lambda_q
        ab = batch if actor_batch is None else actor_batch
        n = ab.actions.shape[0]
        enc_p = state.actor["encoder"]
        trunk_p = {k: v for k, v in state.actor.items() if k != "encoder"}
        sg = jax.lax.stop_gradient
        # "joint": the actor's loss also trains E, through the trunk's input only (E's features
        # stay gradient-stopped where the critics read them for the actor's Q term and for y).
        actor_trains_enc = self.net_cfg.encoder_sharing == "joint"
        ab_vjp = None
        f_c, enc_vjp = jax.vjp(lambda p: self.encode(p, batch.obs), enc_p)
        if actor_batch is None:
            f_ab, f_next = f_c, self.encode(enc_p, batch.next_obs)
        elif actor_trains_enc:  # the actor batch's features need a backward, s_{t+n}'s do not
            f_ab, ab_vjp = jax.vjp(lambda p: self.encode(p, ab.obs), enc_p)
            f_next = self.encode(enc_p, batch.next_obs)
        else:
            both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ab.obs, batch.next_obs)
            f_both = self.encode(enc_p, both)
            f_ab, f_next = f_both[:n], f_both[n:]
        f_ab, f_next = sg(f_ab), sg(f_next)
        # the features' cotangent g_fa is used by "joint" only; XLA drops it otherwise
        pred, next_a, trunk_pull = self._actor_rows(self.actor_trunk_apply, trunk_p, f_ab, f_next,
                                                    diff_input=True)
        merged = cfg.target_in_joint_pass
        if merged:  # the target twins become copy 2 of the joint pass
            next_a = losses.smoothed_target_actions(next_a, key, cfg)
        elif not cfg.split_critic_pass:  # split: the TD side computes y itself
            def target_fn(tp, f, na, b, k):
                return losses.critic_target(lambda p, _obs, a: self.critic_feat_apply(p, f, a),
                                            tp, na, b, k, cfg)

            y = self._side(target_fn, 1)(state.critic_target, f_next, next_a, batch, key)
        target = losses.distill_target(lambda a: self.critic_feat_apply(state.critic, f_ab, a), pred, cfg)
        if cfg.split_critic_pass:
            def td_grads(cp, tp, f, fn, na, b, k):
                y = losses.critic_target(lambda p, _obs, a: self.critic_feat_apply(p, fn, a),
                                         tp, na, b, k, cfg)
                return jax.value_and_grad(
                    lambda p, f_: losses.td_loss(self.critic_feat_apply(p, f_, b.actions), y, b.valid),
                    argnums=(0, 1), has_aux=True)(cp, f)

            (_, m_c), (g_c, g_f) = self._side(td_grads, 1)(
                state.critic, state.critic_target, f_c, f_next, next_a, batch, key)
            g_pred, m_a = self._actor_q_grad(
                lambda cp, a: self.critic_feat_apply(cp, f_ab, a), state, pred, ab, lam_q, target)
        else:
            g_c, g_pred, g_f, m_c, m_a = self._joint_grads_shared(
                state, batch, ab, pred, next_a, f_c, f_ab, f_next, merged, lam_q, target,
                None if merged else y)
        g_trunk, g_fa = trunk_pull(g_pred)
        if actor_trains_enc and actor_batch is None:  # the actor read f_c's values
            g_f = g_f + g_fa
        (g_enc,) = enc_vjp(g_f)
        if ab_vjp is not None:
            (g_enc_a,) = ab_vjp(g_fa)
            g_enc = jax.tree.map(jnp.add, g_enc, g_enc_a)
        return g_c, {**g_trunk, "encoder": g_enc}, {**m_c, **m_a}

    def _rows_pass(self) -> bool:
        """Whether the fused update's joint pass takes the "rows" layout (``cfg.joint_pass``):
        asked for, and the pass is the two-copy one with a row-limited form."""
        c, net = self.cfg, self.net_cfg
        return (c.joint_pass == "rows" and not c.target_in_joint_pass and not c.split_critic_pass
                and net.gru_impl in networks.ROWS_GRU_IMPLS
                and (self.shared_encoder or self.obs_kind == "state"))

    def _joint_rows(self, state, batch, ab, pred, obs, ab_obs, y, lam_q, target, feats=False):
        """``cfg.joint_pass = "rows"``: the joint critic pass as ONE twin-critic pass on the rows
        [TD batch; actor batch] with the online parameters, whose gradients count only the TD
        rows (``networks.rows_limited``): (g_critic, g_pred, m_c, m_a, g_obs). ``obs`` /
        ``ab_obs``: the two batches' observations, or with ``feats`` the shared encoder's
        features (g_obs is then the TD rows' feature cotangent)."""
        cfg = self.cfg
        nb = batch.actions.shape[0]
        net = self._twin_critic(nb)
        cat = lambda a, b: jnp.concatenate([a, b])

        def joint(critic_params, pred, obs):
            both = {"feature": cat(obs, ab_obs)} if feats else jax.tree.map(cat, obs, ab_obs)
            q = net.apply({"params": critic_params}, both, cat(batch.actions, pred))  # [2, 2N]
            l_c, m_c = losses.td_loss(q[:, :nb], y, batch.valid)
            l_a, m_a = losses.actor_objective(pred, q[:, nb:].min(0), ab, cfg, lam_q, target)
            return l_c + l_a, (m_c, m_a)

        (_, (m_c, m_a)), grads = jax.value_and_grad(
            joint, argnums=(0, 1, 2) if feats else (0, 1), has_aux=True)(state.critic, pred, obs)
        return grads[0], grads[1], m_c, m_a, grads[2] if feats else None

    def _joint_grads_shared(self, state, batch, ab, pred, next_a, f_c, f_ab, f_next, merged,
                            lam_q, target, y):
        """The shared-encoder fused update's joint critic pass: (g_critic, g_pred, g_f_c, m_c,
        m_a)."""
        cfg = self.cfg
        sg = jax.lax.stop_gradient
        if self._rows_pass():
            g_c, g_pred, m_c, m_a, g_f = self._joint_rows(
                state, batch, ab, pred, f_c, f_ab, y, lam_q, target, feats=True)
            return g_c, g_pred, g_f, m_c, m_a

        def joint(critic_params, pred, f_c):
            feats, acts = ([f_c, f_ab, f_next], [batch.actions, pred, next_a]) if merged else \
                ([f_c, f_ab], [batch.actions, pred])
            q = jax.vmap(self.critic_feat_apply)(
                self._joint_critics(critic_params, state, merged), jnp.stack(feats), jnp.stack(acts))
            y_ = losses.target_from_next_q(sg(q[2]).min(0), batch, cfg) if merged else y
            l_c, m_c = losses.td_loss(q[0], y_, batch.valid)
            l_a, m_a = losses.actor_objective(pred, q[1].min(0), ab, cfg, lam_q, target)
            return l_c + l_a, (m_c, m_a)

        (_, (m_c, m_a)), (g_c, g_pred, g_f) = jax.value_and_grad(
            joint, argnums=(0, 1, 2), has_aux=True)(state.critic, pred, f_c)
        return g_c, g_pred, g_f, m_c, m_a

    def _actor_q_grad(self, q_fn, state: AgentState, pred, ab, lam_q, target):
        """``split_critic_pass``'s actor side: (∂ actor objective / ∂π(s), metrics), the Q term
        from ``q_fn(critic params, chunks)`` with the critic's parameters gradient-stopped (only
        π(s) gets a cotangent, as in the joint pass's copy 1); no critic pass when λ_Q adds no
        Q term."""
        critic = jax.tree.map(jax.lax.stop_gradient, state.critic)

        def objective(a):
            q_pi = q_fn(critic, a).min(0) if losses._has_q_term(lam_q) else None
            return losses.actor_objective(a, q_pi, ab, self.cfg, lam_q, target)

        (_, m_a), g_pred = jax.value_and_grad(objective, has_aux=True)(pred)
        return g_pred, m_a

    @staticmethod
    def _joint_critics(critic_params, state: AgentState, with_target: bool):
        """The joint pass's twin critics stacked on a leading copy axis: the online twins (copy
        0), their stop-gradient copy (1) and, ``with_target``, the target twins (2, gradient
        stopped)."""
        sg = jax.lax.stop_gradient
        copies = [critic_params, jax.tree.map(sg, critic_params)]
        if with_target:
            copies.append(jax.tree.map(sg, state.critic_target))
        return jax.tree.map(lambda *p: jnp.stack(p), *copies)

    def _side(self, fn, stream: int):
        """``fn`` on side GPU stream ``stream`` with ``cfg.side_streams`` on a GPU, else ``fn``."""
        return streams.on_stream(fn, stream) if self.cfg.side_streams and streams.active() else fn

    @staticmethod
    def _step(tx, grads, opt_state, params):
        """One optimiser step: (new params, new optimiser state)."""
        upd, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, upd), opt_state

    def _finish(self, state: AgentState, actor, actor_opt, critic, critic_opt,
                target=None) -> AgentState:
        """Soft target update (µ = tau; ``target``: already updated) and the new state."""
        if target is None:
            target = state.critic_target
            if self.use_critic:
                target = optax.incremental_update(critic, target, self.cfg.tau)
        return state.replace(
            actor=actor, critic=critic, critic_target=target, actor_opt=actor_opt,
            critic_opt=critic_opt, updates=state.updates + 1,
        )

    def _update_fused(self, state: AgentState, batch, key: jax.Array,
                      actor_batch=None, lambda_q=None) -> tuple[AgentState, dict]:
        g_c, g_a, metrics = self.fused_grads(state, batch, key, actor_batch, lambda_q)

        def critic_step(g, opt_state, params, target):  # nothing reads it until the next update
            params, opt_state = self._step(self.critic_tx, g, opt_state, params)
            target = optax.incremental_update(params, target, self.cfg.tau)
            return params, opt_state, target, optax.global_norm(g)

        critic, critic_opt, target, metrics["critic/grad_norm"] = self._side(critic_step, 2)(
            g_c, state.critic_opt, state.critic, state.critic_target)
        actor, actor_opt = self._step(self.actor_tx, g_a, state.actor_opt, state.actor)
        metrics["actor/grad_norm"] = optax.global_norm(g_a)
        return self._finish(state, actor, actor_opt, critic, critic_opt, target), metrics

    def _update_sequential(self, state: AgentState, batch, key: jax.Array,
                           actor_batch=None, lambda_q=None) -> tuple[AgentState, dict]:
        """Critic step (n-step TD), then actor step against the updated critic."""
        metrics = {}
        critic, critic_opt = state.critic, state.critic_opt
        if self.use_critic:
            (_, m_c), g_c = jax.value_and_grad(self._critic_loss, has_aux=True)(
                critic, state.critic_target, state.actor, batch, key
            )
            critic, critic_opt = self._step(self.critic_tx, g_c, critic_opt, critic)
            metrics.update(m_c)
            metrics["critic/grad_norm"] = optax.global_norm(g_c)
        (_, m_a), g_a = jax.value_and_grad(self._actor_loss, has_aux=True)(
            state.actor, critic, batch if actor_batch is None else actor_batch, lambda_q
        )
        actor, actor_opt = self._step(self.actor_tx, g_a, state.actor_opt, state.actor)
        metrics.update(m_a)
        metrics["actor/grad_norm"] = optax.global_norm(g_a)
        return self._finish(state, actor, actor_opt, critic, critic_opt), metrics

    # ---- acting --------------------------------------------------------------------------------
    def ascend_chunk(self, critic_params, obs: Obs, chunk: jax.Array, steps: int,
                     eta: float | jax.Array) -> jax.Array:
        """``chunk`` [B, C, A] after ``steps`` steps of normalised ascent on min_i Q_i(obs, ·):
        A <- clip(A + eta · g / rms(g), −1, 1), g = ∂ min_i Q_i / ∂A per sample, rms over the
        chunk's C·A entries. ``critic_params``: ``critic_view(state)``; ``eta`` may be traced."""
        return losses.ascend(lambda a: self.critic_apply(critic_params, obs, a), chunk, steps, eta)

    def act(self, params, obs: Obs, key: jax.Array, explore: bool, critic=None,
            updates: jax.Array | None = None) -> jax.Array:
        """Chunk [B, C, A] for normalised obs; exploration adds clip(N(0, σ), −c, c) to the chunk.
        With ``critic`` (``critic_view(state)``) and ``cfg.act_ascent_steps`` > 0 the actor's chunk
        is first moved up the critic (``ascend_chunk``); without it, the actor alone. With
        ``cfg.act_ascent_after`` > 0 the ascent acts only once ``updates`` (the agent's update
        count, a traced scalar; required then) has reached it."""
        chunk = self.actor_apply(params, obs)
        if critic is not None and self.cfg.act_ascent_steps > 0:
            def up(c):
                return self.ascend_chunk(critic, obs, c, self.cfg.act_ascent_steps, self.cfg.act_ascent_eta)

            if self.cfg.act_ascent_after > 0:
                if updates is None:
                    raise ValueError("agent.act_ascent_after > 0: act needs the update count (updates=)")
                # cond: no critic gradients before the gate (under the seeds' vmap both sides run)
                chunk = jax.lax.cond(updates >= self.cfg.act_ascent_after, up, lambda c: c, chunk)
            else:
                chunk = up(chunk)
        if explore:
            noise = jnp.clip(
                self.cfg.explore_noise * jax.random.normal(key, chunk.shape),
                -self.cfg.explore_noise_clip,
                self.cfg.explore_noise_clip,
            )
            chunk = jnp.clip(chunk + noise, -1.0, 1.0)
        return chunk

    def q_diagnostics(self, state: AgentState, batch, nstep: int | jax.Array | None = None) -> dict:
        """Gradient of min-Q at the executed chunk w.r.t. its actions, split into the chunk head
        (first n actions, which enter the n-step target) and tail (0 when n = C): the valid
        samples' mean per-action gradient norm over k < n and over k >= n. ``nstep``: n, a
        Python int or a traced int32 scalar (default ``cfg.nstep``)."""
        n = jnp.asarray(self.cfg.nstep if nstep is None else nstep, jnp.int32)

        def q_of(actions):
            # Samples are independent, so the gradient of the sum is each sample's own gradient.
            return self.critic_apply(self.critic_view(state), batch.obs, actions).min(0).sum()

        g = jax.grad(q_of)(batch.actions)  # [N, C, A] per-sample dQ/dA
        per = jnp.sqrt((g**2).sum(-1))  # [N, C]
        C = per.shape[1]
        in_head = (jnp.arange(C) < n).astype(jnp.float32)  # [C]
        n_f = n.astype(jnp.float32)
        head_per = (per * in_head).sum(1) / n_f  # [N] mean over k < n
        tail_per = (per * (1.0 - in_head)).sum(1) / jnp.maximum(C - n_f, 1.0)  # 0 when n = C
        w = batch.valid.astype(jnp.float32)
        denom = jnp.maximum(w.sum(), 1.0)
        head = (head_per * w).sum() / denom
        tail = (tail_per * w).sum() / denom
        return {"q/grad_head": head, "q/grad_tail": tail}
