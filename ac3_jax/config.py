"""Typed, frozen configuration. Presets live in ``experiments/configs/<name>.json`` (overrides of
these defaults); the CLI (tyro) overrides a preset field by field.

Static fields (shapes: chunk_len, nstep, num_envs, batch sizes, widths) change compiled code;
the rest are plain numbers. Defaults are the paper's hyperparameter table (PAPER.md).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

PRESET_DIR = Path(__file__).resolve().parent.parent / "experiments" / "configs"


@dataclass(frozen=True)
class NetworkConfig:
    hidden: int = 512
    """MLP width of actor, critics, goal net."""
    gru: int = 512
    """GRU hidden size."""
    feature_dim: int = 512
    """Encoder output width."""
    goal_dim: int = 1024
    """Goal-network latent size (paper: 1024)."""
    goal_latent: Literal["raw", "unit"] = "unit"
    """The goal net's output scaled to unit L2 norm ("unit", default), or as is ("raw"). The
    paper leaves the latent's scale open while fixing m = 0.5 for both the triplet margin and
    the anchor threshold. With raw 1024-d latents (median squared norm ~360 after the paper's
    pre-training) no fresh expert state on saucepan_to_hob came within m of the demo bank, so the
    anchor reward never fired; with unit latents 64 % of fresh expert anchor steps do, and 9 %
    of a stalled policy's (experiments/diagnostics/anchor_distances.md)."""
    dtype: Literal["float32", "bfloat16"] = "float32"
    """Compute dtype of the networks' matmuls/convolutions. Parameters, optimiser state, the
    GRU's carried state and gates, LayerNorm statistics, losses and targets stay float32."""
    ln_impl: Literal["flax", "custom", "gemm"] = "gemm"
    """The actor's and critics' trunk LayerNorms (not the encoders'): "flax" (``nn.LayerNorm``)
    or ``networks.FastLayerNorm`` with a hand-written backward, its parameter gradients reduced
    plainly ("custom") or as a matmul with ones ("gemm", the default since 2026-12-24). Same
    parameters and outputs (float32 normalisation, as flax's). A speed option: under the twins'
    and the joint pass's vmaps XLA emitted the critic's two LayerNorm backwards as the update's
    two slowest kernels (211 + 195 µs of 3.3 ms on the H100); with "gemm" the paper update ran
    325.8 updates/s against flax's 300.2 in one process, "custom" 316.6
    (experiments/results/ln_gemm_2026-12-24). On a GPU the float32 ones-matmul runs at JAX's
    default matmul precision, which may round its inputs to TF32 (10-bit mantissa): still
    finer than the bf16 of every other gradient in a bfloat16 update."""
    gru_impl: Literal["autodiff", "custom", "staged", "onestack", "lowres", "dus", "pallas"] = "custom"
    """How the GRU recurrence is differentiated: "custom" (default; ``networks.gru_recurrence``:
    a hand-written backward with the recurrent weight's gradient as one matmul after the loop)
    or "autodiff" (JAX's reverse mode of the unrolled loop). Same math; on an H200 the paper
    update ran 325 instead of 262 updates/s, 457 instead of 510 kernels per update
    (experiments/results/update_rate_2026-12-16/). "pallas": the custom math with one Pallas
    kernel per step each way (``ac3_jax/gru_pallas.py``, 2 + 3 → 1 + 1 kernels per forward +
    backward step; needs ``gru`` a multiple of 16); Pallas' interpreter off the GPU (slow: for
    tests); not timed on a GPU yet. "staged": "custom" with each backward step's cotangents
    materialised once behind an optimisation barrier (``networks.gru_recurrence_staged``, same
    values), a hypothesis about the backward's slow stack fusions: 395.7 against 417.7 on an
    H200 (experiments/results/rows_2026-12-24), slower. "onestack": "custom" whose backward
    stacks the input projections' cotangent directly instead of two arrays it is then built
    from (``networks.gru_recurrence_onestack``; same values, ≈ half the bytes): 392.5 against
    389.4 on the H100 (experiments/results/h100_rows_2026-12-25), inside the noise, so not the
    default. "lowres": "custom" with the forward's residuals saved in the compute dtype (bf16
    in the paper preset) instead of float32 (``networks.gru_recurrence_lowres``): meant to halve
    the reads of the backward's 122-µs gate fusion, gradients within a bf16 rounding of custom's; with
    float32 compute it is custom. 413.9 against 418.1 on an H200, the fusion unmoved
    (experiments/results/h200_lowres_bits_2026-12-25): not the default. "dus": "custom" whose
    backward writes each step's cotangents into [B, C, ·] buffers in place
    (``dynamic_update_slice``) instead of one fusion assembling the whole stack after the loop
    (``networks.gru_recurrence_dus``; same values): 352.0 against 388.7 updates/s at batch 256 on
    the H100, 142.3 against 139.0 at 1024, because XLA folds the in-place writes back into
    fusions that repeat the assembly (experiments/results/h100_dus_2026-12-25): not the default."""
    view_towers: Literal["vmap", "loop"] = "loop"
    """Pixel encoder: the per-camera conv towers vmapped over the camera axis ("vmap": each conv
    becomes one grouped conv) or one ordinary conv per camera on its slice of the same stacked
    parameters ("loop", the default since 2026-12-25). Same parameter tree, outputs and
    gradients for the same parameters (tests/test_networks.py); the two initialise from the
    key differently. The paper_pixels update ran 97.5 updates/s with "loop" against 69.1 with
    "vmap" in one process on an H200: cuDNN's grouped convolutions spent 3.2 ms of each
    update's kernel time slicing channels (nhwcSliceCKernel), while the per-camera convolutions
    take its fast implicit-GEMM kernels (experiments/results/h200_pixel_towers_2026-12-25)."""
    conv_padding: Literal["same", "symmetric"] = "same"
    """Pixel encoder: the padding of the towers' 3×3 stride-2 convs (``networks.conv_padding``).
    "same" is Flax's "SAME", which pads an even input (84, 42) at the end only. "symmetric" pads
    one pixel on each side, PyTorch's ``padding=1``. Output sizes and parameters are the same
    either way, but the function differs by a one-pixel shift of the sampling grid. A cuDNN
    conv pads both sides alike, so XLA's GPU pipeline runs a "same" conv on an even input
    behind an explicit pad of that input, a copy. The paper_pixels update's H200 profile has a
    1.3-ms `loop_pad_fusion` (experiments/results/h200_pixel_towers_2026-12-25), which may be
    such a pad or the 12-channel input's alignment pad; only the GPU can say which.
    "symmetric" is the candidate that would remove the first kind; not timed yet."""
    pad_input_channels: int = 0
    """Pixel encoder, with view_towers = "loop": > 0 appends zero channels to the first conv's
    input (3 colours × frame_stack = 12 in paper_pixels) up to a multiple of this, and zeros to
    its kernel's input axis, so no output or gradient value changes and the parameters keep
    their shape (0: off). 8 or 16 would meet cuDNN's channel alignment. In the H200 profile of
    the loop towers, cuDNN ran `nhwcAddPaddingKernel` (30 launches, 1.1 ms an update) and XLA a
    1.3-ms pad fusion (experiments/results/h200_pixel_towers_2026-12-25); this is the
    candidate for the first and perhaps the second. Not timed yet."""
    vmapped_convs: Literal["grouped", "loop"] = "grouped"
    """Pixel encoder: how its convolutions run when the network is vmapped with its parameters,
    as the seeds of a ``--vmap-seeds`` grid are. "grouped": JAX's own batching, one grouped
    convolution over the members (``feature_group_count`` = seeds), the form the camera-vmapped
    towers showed slow on cuDNN (69.1 against 97.5 updates/s, H200,
    experiments/results/h200_pixel_towers_2026-12-25). "loop": one ordinary convolution per
    member (``ac3_jax.member_conv``), the same values and gradients (tests/test_member_conv.py).
    Without a vmap both are the plain convolution. Not timed yet: "grouped" stays the default
    until the GPU times a 3-seed pixel update both ways (experiments/device/pixel_seeds.sh)."""
    encoder_sharing: Literal["separate", "critic", "joint"] = "separate"
    """AC3 only (chunk-wise BC has one network and trains its own encoder). "separate": actor,
    each critic and each target critic own an encoder (5 encoders). "critic": one encoder,
    stored in the actor's parameters (so acting and evaluation are unchanged) but trained by the
    critics' TD loss alone; the actor trunk and the actor's Q term read its features with the
    gradient stopped, and the target critics read its features of s_{t+n} (DrQ-v2's layout,
    which CQN-AS, the base code of the paper's BiGym runs, also uses; the paper does not say).
    With pixels the encoders are most of an update's FLOPs: shared, one update encodes each
    image once and back-propagates through the critic batch only. Needs agent.fused_update.
    The actor's optimiser applies the encoder's TD gradient, so with agent.max_grad_norm > 0 the
    actor's clip covers it too (off by default). "joint": the same single encoder, trained by
    the TD loss and by the actor's loss (BC and Q terms) through the actor trunk's input; the
    critics still read its features gradient-stopped in the actor's Q term and in y. One more
    encoder backward per update (the actor batch's s_t) than "critic". Why: with "critic" the
    actor's BC loss from pixels stayed at 0.27-0.47 at 9.5k updates where pixel BC, whose loss
    trains its encoder, was at 0.04 (results/pixac3_2026-12-22/): TD-trained features alone
    did not let the actor imitate the demos. The paper_pixels default since 2026-12-22."""


@dataclass(frozen=True)
class AgentConfig:
    chunk_len: int = 16
    """C: actions per chunk."""
    nstep: int = 4
    """n: intra-chunk n-step return horizon (1 <= n <= C). Static in a single run (the reward
    window's length); runs that differ only in it (and the seed) can share one vmapped program
    with n traced over a C-step window (ac3_jax.multiseed.train_members)."""
    gamma: float = 0.99
    tau: float = 0.005
    """Soft target update coefficient µ."""
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    weight_decay: float = 0.01
    """AdamW weight decay (actor and critic)."""
    lambda_bc: float = 1.0
    lambda_q: float = 0.1
    target_noise: float = 0.01
    """σ of the TD3 target smoothing noise."""
    target_noise_clip: float = 0.1
    explore_noise: float = 0.01
    """σ of the exploration noise added to the whole chunk."""
    explore_noise_clip: float = 0.1
    act_ascent_steps: int = 0
    """Beyond the paper: while collecting, move the actor's chunk by this many steps of
    normalised gradient ascent on min_i Q_i(s, ·) before the exploration noise,
    A <- clip(A + act_ascent_eta · g / rms(g), -1, 1) (rms over the chunk's C·A entries), so
    the online data holds successes where the actor alone falls short (test-time ascent lifts
    the reach policies: experiments/results/reach_cpu_qascent_2026-12-17/). Evaluation runs the
    actor alone. 0: off, the paper. Needs method 'ac3' (a critic)."""
    act_ascent_eta: float = 0.03
    """Step per action entry of ``act_ascent_steps``, in the agent's [-1, 1] units."""
    act_ascent_after: int = 0
    """Gradient updates before ``act_ascent_steps`` starts acting (before: the actor alone);
    0: from the start. Motivated by seeds 0–2 of CPU reach, where the early critic's ascent
    lowered success; over six seeds that early harm was not there and the gated collection was
    within the noise of the paper's (experiments/results/reach_cpu_actasc_late_s345_2026-12-18/)."""
    distill_ascent_steps: int = 0
    """Beyond the paper: K > 0 adds to the actor's loss a distillation of the critic's ascent,
    λ_A·(1/B_m)Σ m‖π(s) − sg(ascend^K(π(s)))‖² (reduced over the chunk as agent.bc_reduction;
    m: the Q term's mask), where ascend^K is K steps of the normalised ascent of
    act_ascent_steps on min_i Q_i(s, ·) from π(s), gradient stopped: a regression target the
    critic moves by a bounded step. With K = 1 its gradient is −2λ_A·η·g/rms(g) per sample, a Q
    gradient normalised per sample; K > 1 looks further along the critic. Motivated by test-time
    ascent lifting CPU reach from 0.700 to 0.865 on six seeds, a gap the paper's λ_Q term does
    not close (experiments/results/reach_cpu_qascent_s345_2026-12-18/). It sits beside the λ_Q
    term (set lambda_q=0 for "in place of"). Cost: K critic forward + backward passes on the
    actor batch per update. On six CPU reach seeds (K = 5, λ_A = 1) it scored 0.734 against the
    paper loss's 0.700, within the noise, and left actors that test-time ascent lowers
    (experiments/results/reach_cpu_distill_2026-12-18/). 0: off, the paper. Needs method 'ac3'."""
    distill_ascent_eta: float = 0.03
    """Step per action entry of ``distill_ascent_steps``, in the agent's [-1, 1] units."""
    lambda_distill: float = 1.0
    """λ_A: weight of the ascent-distillation term (used when distill_ascent_steps > 0)."""
    actor_on_all: bool = False
    """Ablation: train the actor on all transitions instead of successful ones only."""
    q_on_all: bool = False
    """Beyond the paper: the actor's Q term −λ_Q·min_i Q(s, π(s)) averaged over all valid
    samples of its batch, the BC term still over the successful ones only. The paper applies
    both to B_succ, so the Q term never acts at states of failed episodes, where a near-miss
    policy stalls (experiments/NOTES.md, reach Q-ascent, 2026-12-17). Needs
    actor_batch='shared' (with merged_batch for half the batch from successful episodes)."""
    batch_size: int = 256
    bc_reduction: Literal["mean", "sum"] = "sum"
    """BC loss per sample: the squared norm ‖π(s) − A‖² over the chunk's C·A entries ('sum', the
    paper's equation) or their mean ('mean', which weakens BC against λ_Q·Q by a factor C·A;
    see experiments/NOTES.md)."""
    bc_past_end: Literal["pad", "mask"] = "pad"
    """The BC term's chunk steps past the episode's end, where the target chunk repeats the
    last action. 'pad' (the paper's padding): they count, so a window that ends inside the
    chunk teaches "hold the last command". 'mask' (beyond the paper): only the in-episode steps
    count, each entry with the same weight as in a full chunk (the squared errors summed, or
    divided by C·A for bc_reduction='mean'). Motivated by reach, where the demos end the step
    both wrists cross the success line and most failures stall a few cm outside it
    (experiments/NOTES.md, reach misses). The critic's chunk input is unchanged."""
    max_grad_norm: float = 0.0
    """Global-norm gradient clipping; 0 disables (the paper clips nothing)."""
    actor_batch: Literal["shared", "success"] = "shared"
    """Where the actor's samples come from. 'shared': the critic's batch, with the actor loss
    averaged over its B_succ successful samples (PAPER.md's masked form). 'success': a batch of
    its own, batch_size samples drawn from successful episodes only (demos and successful online
    episodes) — the paper's separate buffer B_succ (ac3_paper.tex, "Actor Update")."""
    fused_update: bool = True
    """One fused pass per update: the actor runs once on [s; s'], and the critic's TD pass and
    the actor's Q pass share one twin-critic forward/backward, so the actor's Q gradient comes
    from the critic *before* this update's critic step (simultaneous updates). False: the
    sequential order (critic step, then the actor against the updated critic), 8 instead of 4
    chained GRU passes. The paper leaves the order open."""
    target_in_joint_pass: bool = False
    """With ``fused_update``: the target twin critics at (s', π(s') + ε) run as a third copy of
    the joint critic forward (stacked with the online twins' two copies) instead of a pass of
    their own before it: one chained GRU forward fewer per update, the same y (gradient stopped)
    and the same gradients. The backward pass then also carries the (zero-cotangent) target copy."""
    joint_pass: Literal["copies", "rows"] = "rows"
    """With ``fused_update``: how the joint critic pass scores the TD batch (executed chunks;
    parameter gradients) and the actor batch (π(s); gradients to the actions only). "rows"
    (the default since 2026-12-24): one parameter set on the 2N rows of both batches, each
    parametrised layer's backward counting only the first N rows for the parameters
    (``networks.rows_limited``). "copies": the twins vmapped over two stacked parameter sets,
    the second a stop-gradient copy, so the backward also computed (and then dropped) the
    copy's parameter gradients. The same gradients (tested); "rows" ran 391.3 updates/s
    against 362.2 on an H200 (paper preset, batch 256, experiments/results/rows_2026-12-24).
    "rows" applies where the pass has two copies of the online twins and a row-limited form:
    network.gru_impl 'custom', 'staged', 'onestack', 'lowres' or 'dus', state observations or a shared
    encoder, neither target_in_joint_pass nor split_critic_pass; elsewhere the pass is
    "copies". With "rows"
    the critic's encoder uses the 'custom' LayerNorm where network.ln_impl is 'flax'."""
    next_action_pass: Literal["joint", "separate"] = "separate"
    """With ``fused_update``: how the actor computes π(s) (which gets a backward pass) and
    π(s_{t+n}) (forward only: it feeds y). "separate" (the default since 2026-12-24): π(s) with
    its backward and π(s_{t+n}) in a forward of its own. "joint": one forward on the rows
    [s; s_{t+n}], whose backward then also ran over the s_{t+n} rows with a zero cotangent, the
    actor's whole backward on twice the rows it needs. The same values and gradients (tested);
    "separate" ran 382.1 updates/s against 362.2 on an H200, and with joint_pass = rows 416.7
    (experiments/results/rows_2026-12-24)."""
    side_streams: bool = False
    """With ``fused_update``: run the target twins' forward (y) and the critic's optimiser step
    with the soft target update on side GPU streams (XLA stream annotation, ac3_jax/streams.py),
    beside the joint critic forward and the actor's backward of the main stream. Same
    arithmetic; on the CPU, or without ``--xla_gpu_experimental_stream_annotation=true`` in
    XLA_FLAGS (the trainer and the benchmark add it), the same single-stream program. For the
    latency-bound batch-256 update (experiments/NOTES.md, "Trainer")."""
    split_critic_pass: bool = False
    """With ``fused_update``: the TD pass (the online twins at the executed chunk, against the
    target twins' y) and the actor's Q pass (the gradient-stopped twins at π(s)) as two critic
    passes instead of one two-copy stacked pass. The same gradients and metrics. On one stream it
    only adds a chained critic forward/backward; with ``side_streams`` the whole TD side (the
    target's forward, the TD forward and backward) runs on side stream 1, beside the main
    stream's Q pass, its action-only backward and the actor's backward (experiments/NOTES.md,
    "Trainer", session 28)."""
    flat_optimizer: bool = False
    """Run each optimiser (and the global-norm clip) on all parameters raveled into one vector
    (``optax.flatten``): the same AdamW arithmetic in a few large kernels instead of a few per
    parameter array. Changes the optimiser state's layout (checkpoints of one setting do not
    restore into the other)."""


@dataclass(frozen=True)
class RewardConfig:
    shaping: Literal["none", "constant", "linear"] = "constant"
    """Anchor-reward mode: none (AC3-Pure), constant bonus a, or linear (a·t/L)."""
    anchor_interval: int = 16
    """K: anchor points every K episode steps."""
    margin: float = 0.5
    """m: triplet margin and anchor distance threshold."""
    bonus: float = 0.1
    """a: the anchor reward."""
    goal_lr: float = 1e-5
    goal_resamples: int = 5
    goal_epochs: int = 5
    goal_batch: int = 256
    pos_window: int = 5
    neg_gap_frac: float = 0.1
    negs_per_pos: int = 5


@dataclass(frozen=True)
class TrainConfig:
    task: str = "saucepan_to_hob"
    """Task name (see envs.registry.TASKS)."""
    method: Literal["ac3", "bc"] = "ac3"
    """ac3, or chunk-wise BC (same actor, demos only, no critic)."""
    obs: Literal["state", "pixels"] = "state"
    seed: int = 0
    preset: str = ""
    """Name of the preset this config came from (informational)."""
    num_envs: int = 16
    """Vectorised training environments."""
    env_steps_per_iter: int = 16
    """E: vectorised env steps per jitted iteration (E·num_envs transitions)."""
    updates_per_iter: int = 256
    """U: gradient updates per jitted iteration. The paper's ratio (1 update per env transition)
    is U = E·num_envs."""
    presample_block: int = 0
    """Draw the replay batches of this many consecutive updates in one vmapped sample before
    they run (an inner scan of that many updates), so the sampling's ~20 small kernels leave
    the chain that one update is (experiments/NOTES.md, "Trainer"). The same keys, batches and
    updates as 0 (each update draws its own batch), bit for bit; memory: that many batches at
    once (pixels: keep it small). Must divide updates_per_iter. 0: off."""
    total_env_steps: int = 200_000
    """Stop after this many env transitions (for method=bc: this many updates)."""
    max_wall_s: float = 0.0
    """Also stop once this process's wall-clock (start-up and compilation included) passes this
    many seconds (0: no limit); it then evaluates, checkpoints and writes its summary
    (``stopped_early: true``) as at the end. A resumed attempt gets the budget afresh."""
    precompile: bool = True
    """Lower the evaluator and the training iteration at start-up (in that order, the same for
    a fresh and a resumed run, so a resume finds the persistent cache's entries) and compile
    each in a background thread while the goal nets pre-train (``ac3_jax.train.precompile_async``)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (rows = buffer_size // num_envs per env)."""
    num_demos: int = 10
    demo_path: str = ""
    """Demo .npz; empty: demos/<task>.npz, generated by the scripted expert if missing."""
    execution: Literal["ensemble", "open_loop"] = "ensemble"
    """Temporal ensembling (ACT) every step, or each chunk executed open-loop for C steps."""
    ensemble_weight: float = 0.01
    open_loop_steps: int = 0
    """With ``execution = open_loop``: actions executed from each chunk before the next is adopted,
    1..C; 0 = C, the paper's Algorithm 1. Beyond the paper (a receding-horizon head of the chunk)."""
    action_norm: Literal["demo_minmax", "env"] = "demo_minmax"
    """The agent's action space: "demo_minmax" maps each dimension's demo [min, max] (widened by
    action_norm_margin) to [-1, 1] (``agent.ActionNorm``); "env": the env's own [-1, 1]."""
    action_norm_margin: float = 0.1
    """Widening of the demo range for action_norm='demo_minmax', as a fraction of its span."""
    merged_batch: bool = False
    """Draw half of each batch from successful episodes (demos and online)."""
    demo_fraction: float = -1.0
    """Fixed fraction of each batch from the demos; < 0: uniform over demos ∪ online data."""
    actor_demo_fraction: float = -1.0
    """Beyond the paper: a fixed fraction of the actor's own success batch
    (agent.actor_batch='success') drawn from the demos, the rest from successful online
    episodes (all from one source while the other has none); < 0: the critic's rule
    (demo_fraction, or uniform over the successful demo and online starts: the paper's B_succ).
    Why: at CPU scale the uniform rule made that batch ~85 % the agent's own slower successes
    (experiments/NOTES.md, reach λ_Q = 0, 2026-12-17)."""
    frame_stack: int = 4
    """Frames stacked per camera in pixel mode (BiGym: 4); ignored for state observations."""
    augment_pad: int = 4
    """RandomShift padding for pixel observations (0 disables)."""
    augment_impl: Literal["pad", "gather"] = "gather"
    """How RandomShift is computed: "pad" (edge-pad then crop) or "gather" (clamped indices,
    no padded copy; the default since 2026-12-24); equal outputs, a speed option
    (ac3_jax/augment.py): the paper_pixels update ran 62.3 updates/s against pad's 58.8 in one
    process on the H100 (experiments/results/ln_gemm_2026-12-24)."""
    image_size: int = 84
    """Camera resolution in pixel mode (passed to envs.make)."""
    eval_every: int = 10_000
    eval_episodes: int = 25
    eval_ascent_steps: int = 0
    """Beyond the paper, a diagnostic: > 0 also evaluates each checkpoint with the actor's chunk
    moved up min_i Q_i by this many steps of ``Agent.ascend_chunk`` (same resets, metrics under
    ``eval_ascent/``), so one run shows both the paper's actor-only score (``eval/``, the one
    every summary and table uses) and how far its critic points beyond it (at CPU scale on reach
    5 steps of 0.03 lifted 8 of 9 policies: experiments/results/reach_cpu_qascent_2026-12-17/).
    Costs one more evaluation rollout per checkpoint. 0: off. Needs method 'ac3'."""
    eval_ascent_eta: float = 0.03
    """Step per action entry of ``eval_ascent_steps``, in the agent's [-1, 1] units."""
    video_episodes: int = 0
    """Episodes recorded as GIFs (cameras at video_size) at the final evaluation; 0: none."""
    video_size: int = 256
    checkpoint_every: int = 50_000
    log_every: int = 2_000
    """Env steps (method=bc: updates) between train rows; each row carries the window's mean
    losses and Q statistics (target-Q max: the window's max) and the critic's head/tail
    action-gradient norms."""
    run_dir: str = ""
    """Run folder; empty: runs/<task>-<method>-s<seed>."""
    resume: bool = False
    """Continue from the latest checkpoint in run_dir."""
    max_checkpoints: int = 3
    env_options: dict[str, Any] = field(default_factory=dict)
    """Extra keyword options for envs.make (e.g. {"substeps": 2})."""
    progress: bool = True
    network: NetworkConfig = NetworkConfig()
    agent: AgentConfig = AgentConfig()
    reward: RewardConfig = RewardConfig()

    def resolved_run_dir(self) -> Path:
        return Path(self.run_dir or f"runs/{self.task}-{self.method}-s{self.seed}")

    @property
    def transitions_per_iter(self) -> int:
        return self.env_steps_per_iter * self.num_envs


def validate(cfg: TrainConfig, task_names: tuple[str, ...] | None = None) -> None:
    """Fail at start with a message naming the field and the allowed values."""
    a, r = cfg.agent, cfg.reward

    def need(cond: bool, msg: str):
        if not cond:
            raise ValueError(msg)

    if task_names is not None:
        need(cfg.task in task_names, f"task={cfg.task!r} is unknown; valid tasks: {list(task_names)}")
    need(cfg.method in ("ac3", "bc"), f"method={cfg.method!r}; allowed: 'ac3', 'bc'")
    need(cfg.obs in ("state", "pixels"), f"obs={cfg.obs!r}; allowed: 'state', 'pixels'")
    need(a.chunk_len >= 1, f"agent.chunk_len={a.chunk_len} must be >= 1")
    need(1 <= a.nstep <= a.chunk_len, f"agent.nstep={a.nstep} must satisfy 1 <= nstep <= agent.chunk_len={a.chunk_len}")
    need(0.0 < a.gamma <= 1.0, f"agent.gamma={a.gamma} must be in (0, 1]")
    need(0.0 < a.tau <= 1.0, f"agent.tau={a.tau} must be in (0, 1]")
    for name in ("actor_lr", "critic_lr", "weight_decay", "lambda_bc", "lambda_q", "target_noise",
                 "target_noise_clip", "explore_noise", "explore_noise_clip", "max_grad_norm",
                 "act_ascent_steps", "act_ascent_eta", "act_ascent_after",
                 "distill_ascent_steps", "distill_ascent_eta", "lambda_distill"):
        v = getattr(a, name)
        need(v >= 0, f"agent.{name}={v} must be >= 0")
    need(cfg.network.dtype in ("float32", "bfloat16"), f"network.dtype={cfg.network.dtype!r}; allowed: 'float32', 'bfloat16'")
    need(cfg.network.view_towers in ("vmap", "loop"),
         f"network.view_towers={cfg.network.view_towers!r}; allowed: 'vmap', 'loop'")
    need(cfg.network.conv_padding in ("same", "symmetric"),
         f"network.conv_padding={cfg.network.conv_padding!r}; allowed: 'same', 'symmetric'")
    need(cfg.network.vmapped_convs in ("grouped", "loop"),
         f"network.vmapped_convs={cfg.network.vmapped_convs!r}; allowed: 'grouped', 'loop'")
    need(cfg.network.pad_input_channels >= 0,
         f"network.pad_input_channels={cfg.network.pad_input_channels} must be >= 0 (0: off)")
    need(cfg.network.pad_input_channels == 0 or cfg.network.view_towers == "loop",
         f"network.pad_input_channels={cfg.network.pad_input_channels} needs network.view_towers='loop' "
         f"(got {cfg.network.view_towers!r})")
    need(cfg.network.encoder_sharing in ("separate", "critic", "joint"),
         f"network.encoder_sharing={cfg.network.encoder_sharing!r}; allowed: 'separate', 'critic', 'joint'")
    need(not (cfg.method == "ac3" and cfg.network.encoder_sharing != "separate" and not a.fused_update),
         f"network.encoder_sharing={cfg.network.encoder_sharing!r} needs agent.fused_update=True "
         "(the sequential update has no shared-encoder form)")
    need(not (a.side_streams and not a.fused_update),
         "agent.side_streams=True needs agent.fused_update=True (the sequential update's parts all chain)")
    need(not (a.side_streams and a.target_in_joint_pass),
         "agent.side_streams=True with agent.target_in_joint_pass=True; allowed: one of them (both move the target twins' forward)")
    need(not (a.split_critic_pass and not a.fused_update),
         "agent.split_critic_pass=True needs agent.fused_update=True (the sequential update's passes are already apart)")
    need(not (a.split_critic_pass and a.target_in_joint_pass),
         "agent.split_critic_pass=True with agent.target_in_joint_pass=True; allowed: one of them (one splits the joint pass, the other adds a copy to it)")
    need(not (a.target_in_joint_pass and not a.fused_update),
         "agent.target_in_joint_pass=True needs agent.fused_update=True (the sequential update has no joint critic pass)")
    need(a.joint_pass in ("copies", "rows"), f"agent.joint_pass={a.joint_pass!r}; allowed: 'copies', 'rows'")
    need(a.next_action_pass in ("joint", "separate"),
         f"agent.next_action_pass={a.next_action_pass!r}; allowed: 'joint', 'separate'")
    need(cfg.network.ln_impl in ("flax", "custom", "gemm"),
         f"network.ln_impl={cfg.network.ln_impl!r}; allowed: 'flax', 'custom', 'gemm'")
    need(cfg.network.gru_impl in ("autodiff", "custom", "staged", "onestack", "lowres", "dus", "pallas"),
         f"network.gru_impl={cfg.network.gru_impl!r}; allowed: 'autodiff', 'custom', 'staged', 'onestack', "
         f"'lowres', 'dus', 'pallas'")
    need(cfg.network.gru_impl != "pallas" or cfg.network.gru % 16 == 0,
         f"network.gru={cfg.network.gru} with network.gru_impl='pallas'; allowed: a multiple of 16")
    need(cfg.network.goal_latent in ("raw", "unit"),
         f"network.goal_latent={cfg.network.goal_latent!r}; allowed: 'raw', 'unit'")
    for name in ("hidden", "gru", "feature_dim", "goal_dim"):
        v = getattr(cfg.network, name)
        need(v >= 1, f"network.{name}={v} must be >= 1")
    need(a.actor_batch in ("shared", "success"), f"agent.actor_batch={a.actor_batch!r}; allowed: 'shared', 'success'")
    need(not (a.actor_on_all and a.actor_batch == "success"),
         "agent.actor_on_all=True needs agent.actor_batch='shared' (a success-only actor batch has no other transitions)")
    need(not (a.q_on_all and a.actor_batch == "success"),
         "agent.q_on_all=True needs agent.actor_batch='shared' (a success-only actor batch has no other transitions)")
    need(a.act_ascent_steps == 0 or cfg.method == "ac3",
         f"agent.act_ascent_steps={a.act_ascent_steps} needs method='ac3' (method={cfg.method!r} has no critic)")
    need(a.distill_ascent_steps == 0 or cfg.method == "ac3",
         f"agent.distill_ascent_steps={a.distill_ascent_steps} needs method='ac3' (method={cfg.method!r} has no critic)")
    need(a.distill_ascent_steps == 0 or a.distill_ascent_eta > 0,
         f"agent.distill_ascent_eta={a.distill_ascent_eta} must be > 0 when agent.distill_ascent_steps > 0")
    need(cfg.eval_ascent_steps >= 0, f"eval_ascent_steps={cfg.eval_ascent_steps} must be >= 0 (0: off)")
    need(cfg.eval_ascent_eta > 0, f"eval_ascent_eta={cfg.eval_ascent_eta} must be > 0")
    need(cfg.eval_ascent_steps == 0 or cfg.method == "ac3",
         f"eval_ascent_steps={cfg.eval_ascent_steps} needs method='ac3' (method={cfg.method!r} has no critic)")
    need(a.bc_reduction in ("mean", "sum"), f"agent.bc_reduction={a.bc_reduction!r}; allowed: 'mean', 'sum'")
    need(a.bc_past_end in ("pad", "mask"), f"agent.bc_past_end={a.bc_past_end!r}; allowed: 'pad', 'mask'")
    need(r.shaping in ("none", "constant", "linear"), f"reward.shaping={r.shaping!r}; allowed: 'none', 'constant', 'linear'")
    for name in ("anchor_interval", "goal_resamples", "goal_epochs", "goal_batch", "negs_per_pos"):
        v = getattr(r, name)
        need(v >= 1, f"reward.{name}={v} must be >= 1")
    for name in ("margin", "bonus", "goal_lr", "neg_gap_frac"):
        v = getattr(r, name)
        need(v >= 0, f"reward.{name}={v} must be >= 0")
    for name in ("num_envs", "env_steps_per_iter", "updates_per_iter", "eval_episodes", "num_demos",
                 "max_checkpoints"):
        v = getattr(cfg, name)
        need(v >= 1, f"{name}={v} must be >= 1")
    for name in ("total_env_steps", "eval_every", "checkpoint_every", "log_every"):
        v = getattr(cfg, name)
        need(v > 0, f"{name}={v} must be > 0")
    need(cfg.execution in ("ensemble", "open_loop"), f"execution={cfg.execution!r}; allowed: 'ensemble', 'open_loop'")
    need(cfg.presample_block >= 0 and (cfg.presample_block == 0 or cfg.updates_per_iter % cfg.presample_block == 0),
         f"presample_block={cfg.presample_block}; allowed: 0 (off) or a divisor of updates_per_iter={cfg.updates_per_iter}")
    need(cfg.max_wall_s >= 0, f"max_wall_s={cfg.max_wall_s} must be >= 0 (0: no limit)")
    need(cfg.video_episodes >= 0, f"video_episodes={cfg.video_episodes} must be >= 0")
    need(cfg.video_size >= 8, f"video_size={cfg.video_size} must be >= 8")
    need(cfg.frame_stack >= 1, f"frame_stack={cfg.frame_stack} must be >= 1")
    need(cfg.augment_pad >= 0, f"augment_pad={cfg.augment_pad} must be >= 0")
    need(cfg.augment_impl in ("pad", "gather"), f"augment_impl={cfg.augment_impl!r}; allowed: 'pad', 'gather'")
    need(cfg.image_size >= 8, f"image_size={cfg.image_size} must be >= 8")
    need(cfg.action_norm in ("demo_minmax", "env"), f"action_norm={cfg.action_norm!r}; allowed: 'demo_minmax', 'env'")
    need(cfg.action_norm_margin >= 0, f"action_norm_margin={cfg.action_norm_margin} must be >= 0")
    need(cfg.ensemble_weight >= 0, f"ensemble_weight={cfg.ensemble_weight} must be >= 0")
    need(isinstance(cfg.open_loop_steps, int) and 0 <= cfg.open_loop_steps <= cfg.agent.chunk_len,
         f"open_loop_steps={cfg.open_loop_steps!r}; allowed: an integer in 0..agent.chunk_len="
         f"{cfg.agent.chunk_len} (0: the whole chunk)")
    need(cfg.open_loop_steps == 0 or cfg.execution == "open_loop",
         f"open_loop_steps={cfg.open_loop_steps} needs execution='open_loop' (got {cfg.execution!r})")
    need(cfg.demo_fraction <= 1.0, f"demo_fraction={cfg.demo_fraction} must be <= 1 (< 0 for uniform)")
    need(cfg.actor_demo_fraction <= 1.0,
         f"actor_demo_fraction={cfg.actor_demo_fraction} must be <= 1 (< 0: the critic's rule)")
    need(cfg.actor_demo_fraction < 0 or a.actor_batch == "success",
         f"actor_demo_fraction={cfg.actor_demo_fraction} needs agent.actor_batch='success' "
         f"(got {a.actor_batch!r}); allowed with 'shared': a value < 0")
    rows = cfg.buffer_size // cfg.num_envs
    need(rows >= a.chunk_len + 2, f"buffer_size={cfg.buffer_size} gives {rows} rows per env; need >= agent.chunk_len + 2 = {a.chunk_len + 2}")
    need(a.batch_size >= 1, f"agent.batch_size={a.batch_size} must be >= 1")
    need(a.batch_size <= cfg.buffer_size, f"agent.batch_size={a.batch_size} is larger than buffer_size={cfg.buffer_size}")


# ---- presets ---------------------------------------------------------------------------------
def _merge(base: Any, overrides: dict[str, Any]) -> Any:
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(base)}
    for k, v in overrides.items():
        if k not in fields:
            raise ValueError(f"unknown config field {k!r} in preset; valid: {sorted(fields)}")
        cur = getattr(base, k)
        kwargs[k] = _merge(cur, v) if dataclasses.is_dataclass(cur) and isinstance(v, dict) else v
    return dataclasses.replace(base, **kwargs)


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def load_preset(name: str, base: TrainConfig | None = None) -> TrainConfig:
    path = PRESET_DIR / f"{name}.json"
    if not path.exists():
        raise ValueError(f"preset={name!r} not found; available presets: {available_presets()}")
    overrides = json.loads(path.read_text())
    overrides.pop("_comment", None)
    cfg = _merge(base or TrainConfig(), overrides)
    return dataclasses.replace(cfg, preset=name)


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(d: dict[str, Any]) -> TrainConfig:
    return _merge(TrainConfig(), d)
