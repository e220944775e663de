"""Task registry: ``make(name, **options)`` builds a task by name."""

from __future__ import annotations

from typing import Any, Callable

from envs.core import Env


def _reach_target_dual(**options: Any) -> Env:
    from envs.tasks.reach_target_dual import ReachTargetDual

    return ReachTargetDual(**options)


def _saucepan_to_hob(**options: Any) -> Env:
    from envs.tasks.saucepan_to_hob import SaucepanToHob

    return SaucepanToHob(**options)


def _probe_countdown(**options: Any) -> Env:
    from envs.tasks.probe import ProbeCountdown

    return ProbeCountdown(**options)


_BUILDERS: dict[str, Callable[..., Env]] = {
    "reach_target_dual": _reach_target_dual,
    "saucepan_to_hob": _saucepan_to_hob,
    "probe_countdown": _probe_countdown,  # pure-JAX probe with a known Q (tests, smoke runs)
}
TASKS: tuple[str, ...] = tuple(_BUILDERS)
MJX_TASKS: tuple[str, ...] = ("reach_target_dual", "saucepan_to_hob")  # robot tasks with experts


def make(name: str, **options: Any) -> Env:
    """Build task ``name`` (one of :data:`TASKS`).

    Options (MJX tasks): ``obs`` ("state" or "pixels"), ``camera_names`` (pixel cameras,
    default ("head", "left_wrist", "right_wrist")), ``image_size`` (pixels, int >= 8, default 84),
    ``substeps`` (physics steps per control step), ``timestep`` (physics step, s).
    Unknown names and bad option values raise ValueError.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {list(TASKS)}")
    return _BUILDERS[name](**options)
