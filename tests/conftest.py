"""One XLA compilation cache for the whole test session.

Most trainer tests compile the same tiny iteration (``tests.probe_utils.tiny_config``: the run
folder, step budget and checkpoint cadence are not part of the program), and on the 2-core CI
machine each compile costs 20-40 s. With JAX's persistent cache pointed at a folder of this
session, the first test that compiles a program pays for it and the rest load it. The folder is
new for every session and removed at its end, so nothing compiled by another version of the code
is ever reused. Tests that need their own cache (``experiments.run.compile_cache``) swap it in
and restore this one; subprocesses do not inherit it (it is set through ``jax.config``, not the
environment). ``AC3_TEST_NO_CACHE=1`` turns it off.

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


def pytest_configure(config):
    global _DIR, _OWNER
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
