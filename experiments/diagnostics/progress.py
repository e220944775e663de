"""Task-progress measures for saucepan_to_hob, computed from the privileged observation.

Used by the diagnostics scripts to say how far an episode got, not only whether it succeeded:
reach (the TCP of the hand that should grasp within 3 cm of the handle centre), grasp (that
hand's pads touch the pan), lift (pan origin 3 cm above its start), pulled out (pan centre in
front of the cabinet's open front, x < 0.59 - 0.10), raised (pan bottom above the counter top,
z > 0.86), over hob (pan xy within 0.10 m of the hob centre while above the counter), on hob
(contact flag), success (on hob, released) and fail (floor / fell).

Privileged layout (envs/tasks/saucepan_to_hob.py): 0-2 pan pos, 15-17 handle centre,
21-23 left TCP - handle, 24-26 right TCP - handle, 27 pan on hob, 28 left pads touch pan,
29 right pads touch pan. Proprio 20/21: gripper openings.
"""

from __future__ import annotations

import numpy as np

HOB_XY = np.array([0.85, -0.2])
COUNTER_TOP = 0.86
CABINET_FRONT = 0.59

PHASES = ("reach", "grasp", "lift", "pulled_out", "raised", "over_hob", "on_hob", "success")


def phase_masks(priv: np.ndarray, z0: float | None = None) -> dict[str, np.ndarray]:
    """priv: f32[T, 30] privileged observations; ``z0``: the pan's start height (default: the
    first row's). Returns, per phase but ``success``, bool [T]: whether each row shows it. The
    task's ``SaucepanToHob.progress`` computes the same flags from the env state (tested)."""
    p = np.asarray(priv, np.float64)
    pan = p[:, 0:3]
    dl = np.linalg.norm(p[:, 21:24], axis=1)
    dr = np.linalg.norm(p[:, 24:27], axis=1)
    held = (p[:, 28] > 0.5) | (p[:, 29] > 0.5)
    z0 = pan[0, 2] if z0 is None else z0
    hob_d = np.linalg.norm(pan[:, :2] - HOB_XY, axis=1)
    return {
        "reach": np.minimum(dl, dr) < 0.03,
        "grasp": held,
        "lift": held & (pan[:, 2] > z0 + 0.03),
        "pulled_out": pan[:, 0] < CABINET_FRONT - 0.10,
        "raised": pan[:, 2] > COUNTER_TOP,
        "over_hob": (hob_d < 0.10) & (pan[:, 2] > COUNTER_TOP),
        "on_hob": p[:, 27] > 0.5,
    }


def episode_progress(priv: np.ndarray, length: int, success: bool, fail: bool = False) -> dict:
    """priv: f32[T+1, 30] privileged observations of one episode (reset obs first); only the
    first ``length + 1`` rows are used. Returns per-phase booleans, first step of each, and
    end-of-episode numbers."""
    p = np.asarray(priv[: length + 1], np.float64)
    pan = p[:, 0:3]
    dl = np.linalg.norm(p[:, 21:24], axis=1)
    dr = np.linalg.norm(p[:, 24:27], axis=1)
    hold_l, hold_r = p[:, 28] > 0.5, p[:, 29] > 0.5
    held = hold_l | hold_r
    dmin = np.minimum(dl, dr)
    z0 = pan[0, 2]
    hob_d = np.linalg.norm(pan[:, :2] - HOB_XY, axis=1)
    masks = phase_masks(p)
    out = {}
    for k, m in masks.items():
        out[k] = bool(m.any())
        out[f"t_{k}"] = int(np.argmax(m)) if m.any() else -1
    out["success"] = bool(success)
    out["fail"] = bool(fail)
    out["length"] = int(length)
    out["min_tcp_handle_left"] = float(dl.min())
    out["min_tcp_handle_right"] = float(dr.min())
    out["min_tcp_handle"] = float(dmin.min())
    out["held_steps"] = int(held.sum())
    out["held_left_steps"] = int(hold_l.sum())
    out["held_right_steps"] = int(hold_r.sum())
    out["max_pan_rise"] = float(pan[:, 2].max() - z0)
    out["end_pan"] = pan[-1].round(3).tolist()
    out["end_pan_hob_xy_dist"] = float(hob_d[-1])
    out["min_pan_hob_xy_dist"] = float(hob_d.min())
    return out


def summarise(rows: list[dict]) -> dict:
    """Fraction of episodes reaching each phase, and means of the numeric measures."""
    n = len(rows)
    s = {f"frac_{k}": float(np.mean([r[k] for r in rows])) for k in PHASES + ("fail",)}
    for k in ("min_tcp_handle", "held_steps", "max_pan_rise", "end_pan_hob_xy_dist", "min_pan_hob_xy_dist", "length"):
        v = np.array([r[k] for r in rows], float)
        s[f"mean_{k}"] = float(v.mean())
        s[f"median_{k}"] = float(np.median(v))
    s["n"] = n
    return s
