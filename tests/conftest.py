"""One XLA compilation cache for the whole test session.

Most trainer tests compile the same tiny iteration (``tests.probe_utils.tiny_config``: the run
folder, step budget and checkpoint cadence are not part of the program), and on the 2-core CI
machine each compile costs 20-40 s. With JAX's persistent cache pointed at a folder of this
session, the first test that compiles a program pays for it and the rest load it. The folder is
new for every session and removed at its end, so nothing compiled by another version of the code
is ever reused. Tests that need their own cache (``experiments.run.compile_cache``) swap it in
and restore this one; subprocesses do not inherit it (it is set through ``jax.config``, not the
environment). ``AC3_TEST_NO_CACHE=1`` turns it off.

The tests compile far more than they run, so they compile at XLA's backend optimisation level 0
(``--xla_backend_optimization_level=0`` added to ``XLA_FLAGS`` before any backend starts; the
subprocesses that tests start inherit it). On the 2-core machine the two-worker suite went from
34.0 to 26.9 min with it (experiments/results/cpu_suite_2026-12-17/). A test that runs a long
loop gets slower (the critic-learns test 89 -> 110 s), and results can differ from an optimised
build in the last float bits, which no test depends on: each compares programs built with the
same flags, or a reference within a tolerance. ``AC3_TEST_FULL_OPT=1`` keeps XLA's default, and an
``XLA_FLAGS`` that already names the level is left as it is.

Under pytest-xdist (``make test`` runs two workers, ``--dist loadfile``) the controller makes the
folder and the workers share it: it names it in ``AC3_TEST_XLA_CACHE`` before they start. Two
workers writing the same entry at once is harmless: JAX treats an unreadable entry as a miss.
"""

import os
import shutil
import tempfile

_DIR = None
_OWNER = False
_ENV = "AC3_TEST_XLA_CACHE"


_OPT_FLAG = "--xla_backend_optimization_level"


def _compile_fast() -> None:
    """Add the optimisation level 0 flag to XLA_FLAGS unless told not to (module docstring)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("AC3_TEST_FULL_OPT") == "1" or _OPT_FLAG in flags:
        return
    os.environ["XLA_FLAGS"] = f"{flags} {_OPT_FLAG}=0".strip()


def pytest_configure(config):
    global _DIR, _OWNER
    _compile_fast()  # before anything starts a jax backend
    if os.environ.get("AC3_TEST_NO_CACHE") == "1":
        return
    import jax

    worker = hasattr(config, "workerinput")
    if worker and os.environ.get(_ENV):
        _DIR = os.environ[_ENV]
    else:
        _DIR = tempfile.mkdtemp(prefix="ac3-test-xla-cache-")
        _OWNER = True
        os.environ[_ENV] = _DIR  # for xdist workers, started after this hook
    jax.config.update("jax_compilation_cache_dir", _DIR)
    # only programs that take a while to compile: small ones are cheaper to rebuild than to store
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_unconfigure(config):
    if _DIR is not None and _OWNER:
        shutil.rmtree(_DIR, ignore_errors=True)
        os.environ.pop(_ENV, None)
