"""What the agent sees: saucepan_to_hob's three cameras at reset and along one expert episode.

Runs the scripted expert in pixel mode (``obs="pixels"``, 84x84) on one seed and, at a few
control steps, puts the agent's 84x84 observation (``state.obs["pixels"]``, upscaled with
nearest-neighbour so every agent pixel stays visible) next to a 256x256 render of the same
cameras from the same state (``envs.views.render_views``). Writes
``experiments/results/camera_views.png``.

    JAX_PLATFORMS=cpu .venv/bin/python -m experiments.make_camera_figure
    (about 2 minutes on a 2-core CPU: compiling the pixel-mode step and the expert dominates)
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from envs.experts import make_expert  # noqa: E402
from envs.views import render_views  # noqa: E402

LABELS = {0: "reset", 60: "grasp", 110: "pulled out", 150: "carried to the hob"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="saucepan_to_hob")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--steps", default="0,60,110,150", help="control steps to show (comma list)")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--view-size", type=int, default=256)
    p.add_argument("--out", default="experiments/results/camera_views.png")
    args = p.parse_args()
    steps = sorted(int(s) for s in args.steps.split(","))

    t0 = time.time()
    env = envs.make(args.task, obs="pixels", image_size=args.image_size)
    expert = make_expert(env)
    k_env, k_exp = jax.random.split(jax.random.key(args.seed))  # as envs.experts.common.rollout
    state = jax.jit(env.reset)(k_env)
    carry = jax.jit(expert.init)(k_exp, state)

    @jax.jit
    def advance(state, carry):
        action, carry = expert.act(carry, state)
        return env.step(state, action), carry

    shots = []
    for t in range(steps[-1] + 1):
        if t in steps:
            shots.append((t, np.asarray(state.obs["pixels"]), render_views(env, state, args.view_size)))
        if t < steps[-1]:
            state, carry = advance(state, carry)
    print(f"rendered {len(shots)} states in {time.time() - t0:.0f} s")

    names = env.camera_names
    C = len(names)
    fig, axes = plt.subplots(len(shots), 2 * C, figsize=(2.3 * 2 * C, 2.5 * len(shots) + 0.4), squeeze=False)
    for r, (t, small, big) in enumerate(shots):
        label = LABELS.get(t, "")
        for c in range(C):
            for j, (img, kind) in enumerate(((small[c], f"agent {small.shape[1]}x{small.shape[2]}"),
                                             (big[c], f"{big.shape[1]}x{big.shape[2]}"))):
                ax = axes[r, j * C + c]
                ax.imshow(img, interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(f"{names[c]} ({kind})", fontsize=8)
            if c == 0:
                axes[r, 0].set_ylabel(f"step {t}" + (f"\n{label}" if label else ""), fontsize=9)
    fig.suptitle(f"{args.task}, seed {args.seed}, scripted expert: left, the agent's pixel observation "
                 f"(obs['pixels'], nearest-neighbour upscaled); right, the same cameras at "
                 f"{args.view_size}x{args.view_size}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
