"""Data check of demos/saucepan_to_hob.npz (numpy only, seconds).

Checks: action ranges (must lie in [-1, 1], the actor's tanh range; how many entries sit on
the clip bounds +-1, where tanh needs large pre-activations), which hand each demo uses (grip
commands) and what the idle hand does, how much the start observations differ between demos,
the observation-normalisation statistics exactly as ac3_jax/agent.py builds them (mean, std
over valid rows incl. the terminal one, std floored at 1e-2): constant / floored dims, and
how many demo stds a typical fresh-reset observation is from the mean; action-target spread at
step 0 (the part of the first chunk that no observation can explain: the hand choice).

python -m experiments.diagnostics.data_check [--demos demos/saucepan_to_hob.npz] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

PRIV_NAMES = (
    [f"pan_pos_{c}" for c in "xyz"] + [f"pan_xaxis_{c}" for c in "xyz"] + [f"pan_yaxis_{c}" for c in "xyz"]
    + [f"pan_linvel_{c}" for c in "xyz"] + [f"pan_angvel_{c}" for c in "xyz"] + [f"handle_{c}" for c in "xyz"]
    + [f"hob_{c}" for c in "xyz"] + [f"ltcp_handle_{c}" for c in "xyz"] + [f"rtcp_handle_{c}" for c in "xyz"]
    + ["flag_on_hob", "flag_left_holds", "flag_right_holds"]
)
PROPRIO_NAMES = (
    [f"qpos_{s}{j}" for s in "LR" for j in ("pitch", "roll", "yaw", "elbow", "wrist")]
    + [f"qvel_{s}{j}" for s in "LR" for j in ("pitch", "roll", "yaw", "elbow", "wrist")]
    + ["grip_open_L", "grip_open_R", "base_x", "base_y", "base_z", "base_cos", "base_sin", "base_vx", "base_vy", "base_vz", "base_wz"]
)
ACTION_NAMES = ["dx", "dy", "dz", "drz"] + [f"{s}_{j}" for s in "LR" for j in ("pitch", "roll", "yaw", "elbow", "wrist")] + ["L_grip", "R_grip"]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", default="demos/saucepan_to_hob.npz")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    z = np.load(args.demos)
    L = z["lengths"].astype(int)
    D = len(L)
    acts = [z["actions"][i, : L[i]] for i in range(D)]
    A = np.concatenate(acts)
    res = {"num_demos": D, "lengths": L.tolist(), "seeds": z["seeds"].tolist(), "transitions": int(L.sum())}

    # ---- actions
    res["action_min"] = dict(zip(ACTION_NAMES, A.min(0).round(3).tolist()))
    res["action_max"] = dict(zip(ACTION_NAMES, A.max(0).round(3).tolist()))
    res["action_outside_unit"] = int((np.abs(A) > 1.0 + 1e-6).sum())
    res["action_at_bound_frac"] = dict(zip(ACTION_NAMES, (np.abs(A) > 0.999).mean(0).round(3).tolist()))
    res["action_abs_gt_0.95_frac_all"] = float((np.abs(A) > 0.95).mean())
    hands = ["left" if a[:, 14].max() > 0 else "right" for a in acts]
    res["hand_per_demo"] = hands
    # base-delta magnitudes in physical units (bound 0.1 m, 0.5 rad per control step)
    res["base_delta_abs_max_normalised"] = np.abs(A[:, :4]).max(0).round(4).tolist()

    # ---- start observations
    for key, names in (("privileged", PRIV_NAMES), ("proprio", PROPRIO_NAMES)):
        o0 = z[f"obs/{key}"][:, 0]
        spread = o0.std(0)
        res[f"start_{key}_dims_that_vary"] = [names[j] for j in np.where(spread > 1e-6)[0]]

    # ---- first-step action: the idle / active arm targets depend on the hand
    a0 = np.stack([a[0] for a in acts])
    a_first16 = np.stack([a[:16] for a in acts])  # [D, 16, A] the first chunk's targets
    mean_chunk = a_first16.mean(0)
    res["first_chunk_sq_err_of_mean_per_demo(sum over CxA)"] = ((a_first16 - mean_chunk) ** 2).sum((1, 2)).round(3).tolist()
    for h in ("left", "right"):
        sel = [i for i in range(D) if hands[i] == h]
        res[f"first_chunk_mean_{h}"] = {
            n: a_first16[sel][:, -1, j].mean().round(3).item() for j, n in enumerate(ACTION_NAMES) if 4 <= j < 14
        }
    res["first_action_std_across_demos"] = dict(zip(ACTION_NAMES, a0.std(0).round(4).tolist()))

    # ---- normalisation statistics as ac3_jax.agent.obs_norm_from_demos computes them
    T = z["obs/proprio"].shape[1]
    valid = (np.arange(T)[None, :] <= L[:, None])
    norm = {}
    for key, names in (("privileged", PRIV_NAMES), ("proprio", PROPRIO_NAMES)):
        x = z[f"obs/{key}"][valid].astype(np.float64)
        mu, sd = x.mean(0), x.std(0)
        floored = sd < 1e-2
        norm[key] = {
            "std_raw": dict(zip(names, sd.round(5).tolist())),
            "floored_dims": [names[j] for j in np.where(floored)[0]],
            "exactly_constant_dims": [names[j] for j in np.where(sd < 1e-7)[0]],
            "normalised_abs_max": dict(zip(names, (np.abs(x - mu) / np.maximum(sd, 1e-2)).max(0).round(2).tolist())),
        }
        # start states: how far a reset obs is from the mean in std units (all demos' t=0)
        o0 = z[f"obs/{key}"][:, 0].astype(np.float64)
        zs = (o0 - mu) / np.maximum(sd, 1e-2)
        norm[key]["start_obs_abs_z_max"] = float(np.abs(zs).max())
        norm[key]["start_obs_abs_z_max_dim"] = names[int(np.abs(zs).max(0).argmax())]
    res["obs_norm"] = norm
    s = json.dumps(res, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(s)
    # compact print
    for k, v in res.items():
        if k != "obs_norm":
            print(k, ":", v)
    for key in norm:
        print(f"[{key}] floored dims:", norm[key]["floored_dims"])
        print(f"[{key}] constant dims:", norm[key]["exactly_constant_dims"])
        print(f"[{key}] start obs |z| max: {norm[key]['start_obs_abs_z_max']:.2f} ({norm[key]['start_obs_abs_z_max_dim']})")
        big = {n: v for n, v in norm[key]["normalised_abs_max"].items() if v > 6}
        print(f"[{key}] dims whose normalised |value| exceeds 6 somewhere in the demos:", big)
    return res


if __name__ == "__main__":
    main()
