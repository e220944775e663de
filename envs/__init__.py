"""MJX bimanual mobile-manipulation tasks (BiGym analogues). ``envs.make(name, **options)``."""
