"""MJX bimanual mobile-manipulation tasks (BiGym analogues). ``envs.make(name, **options)``."""

from envs.registry import MJX_TASKS, TASKS, make

__all__ = ["MJX_TASKS", "TASKS", "make"]
