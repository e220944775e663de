"""Scripted experts (task-space waypoints -> damped least-squares IK -> normalised actions).

``make_expert(env)`` returns the expert of a task built by ``envs.make``.
"""

from __future__ import annotations

from typing import Any


def make_expert(env: Any, **options: Any):
    name = getattr(env, "name", None)
    if name == "reach_target_dual":
        from envs.experts.reach_target_dual import ReachTargetDualExpert

        return ReachTargetDualExpert(env, **options)
    if name == "saucepan_to_hob":
        from envs.experts.saucepan_to_hob import SaucepanToHobExpert

        return SaucepanToHobExpert(env, **options)
    raise ValueError(f"no scripted expert for task {name!r}; experts exist for ['reach_target_dual', 'saucepan_to_hob']")
