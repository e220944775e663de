"""Scripted experts (task-space waypoints -> damped least-squares IK -> normalised actions).

``make_expert(env)`` returns the expert of a task built by ``envs.make``;
``make_expert(env, human={...})`` wraps it in :class:`envs.experts.human.HumanLike` (varied
speed, pauses, correlated jitter; ``human={}`` is the preset ``envs.experts.human.HUMAN_PRESET``).
"""

from __future__ import annotations

from typing import Any


def make_expert(env: Any, human: dict[str, Any] | bool | None = None, **options: Any):
    """The task's scripted expert, built with ``options``. ``human``: None / False (default: the
    plain expert, unchanged), a dict of HumanLike fields (``speed``, ``pause_prob``,
    ``pause_len``, ``jitter``, ``jitter_corr``; missing ones from the preset), or True (the
    preset). Unknown fields or bad values raise ValueError naming the field."""
    if human is not None and not isinstance(human, (bool, dict)):
        raise ValueError(f"human must be None, a bool or a dict of human-like options, got {human!r}")
    if human is None or human is False:
        return _make_plain(env, **options)
    from envs.experts.human import HumanLike

    return HumanLike(_make_plain(env, **options), env, **({} if human is True else human))


def _make_plain(env: Any, **options: Any):
    name = getattr(env, "name", None)
    if name == "reach_target_dual":
        from envs.experts.reach_target_dual import ReachTargetDualExpert

        return ReachTargetDualExpert(env, **options)
    if name == "saucepan_to_hob":
        from envs.experts.saucepan_to_hob import SaucepanToHobExpert

        return SaucepanToHobExpert(env, **options)
    raise ValueError(f"no scripted expert for task {name!r}; experts exist for ['reach_target_dual', 'saucepan_to_hob']")
