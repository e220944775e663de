"""Orbax checkpoints of the whole training state (params, optimisers, replay, env state, keys,
counters) plus the config JSON and a format version.

The state pytree is saved as its flat list of leaves; restoring rebuilds it into the tree
structure of a freshly initialised state (the abstract target), after checking that structure,
shapes and dtypes match. So any pytree (MJX data, flax structs) round-trips bit for bit, and a
checkpoint of another config, version or a damaged file is refused with a message.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

FORMAT_VERSION = 2  # 2: signature from leaf key paths (1 used the treedef repr, see _signature)


class CheckpointError(ValueError):
    pass


def _signature(tree: Any) -> str:
    """Hash of every leaf's key path, shape and dtype. Not the treedef's repr: MJX's Contact
    keeps static NumPy fields whose repr holds object addresses, which differ between processes
    (format 1 used the repr, so a saucepan run could not resume in a new process)."""
    with_path, _ = jax.tree_util.tree_flatten_with_path(tree)
    desc = ";".join(
        f"{jax.tree_util.keystr(p)}={np.shape(l)}:{l.dtype if hasattr(l, 'dtype') else np.asarray(l).dtype}"
        for p, l in with_path
    )
    return hashlib.sha256(desc.encode()).hexdigest()


class Checkpointer:
    def __init__(self, directory: Path, max_to_keep: int = 3):
        self.directory = Path(directory).resolve()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, config: dict, extra: dict | None = None) -> None:
        leaves = jax.tree.leaves(state)
        meta = {
            "format_version": FORMAT_VERSION,
            "config": config,
            "num_leaves": len(leaves),
            "signature": _signature(state),
            **(extra or {}),
        }
        self.manager.save(
            step,
            args=ocp.args.Composite(
                # Orbax refuses zero-size arrays; they carry no data (the signature records their
                # shapes), so they are rebuilt from the target on restore.
                state=ocp.args.StandardSave(
                    {f"{i:06d}": l for i, l in enumerate(leaves) if np.size(l) > 0}
                ),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,
        )
        self.manager.wait_until_finished()

    def restore(self, target: Any, step: int | None = None) -> tuple[Any, dict]:
        """Restore into the structure of ``target`` (a state built from the same config)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        try:
            meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # noqa: BLE001 - any failure here means an unreadable checkpoint
            raise CheckpointError(f"checkpoint {self.directory}/{step} has unreadable metadata (corrupt?): {e}") from e
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} has format_version={meta.get('format_version')}, "
                f"this code reads {FORMAT_VERSION}"
            )
        if meta.get("signature") != _signature(target):
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} does not match this config's state structure "
                "(different task, shapes or code version); refusing to restore"
            )
        leaves, treedef = jax.tree.flatten(target)
        # Restored as NumPy, then put on the default device uncommitted (one device_put of the
        # whole list: no per-leaf program, unlike jnp.asarray), like the arrays a fresh init
        # returns. Orbax's own device restore gives committed arrays, and jit lowers
        # committed arguments with explicit shardings: a different program, so every resumed run
        # compiled its iteration again (seen on CPU as a second persistent-cache entry,
        # tests/test_device_scripts.py; experiments/NOTES.md, session 11).
        abstract = {f"{i:06d}": np.empty(np.shape(l), l.dtype)
                    for i, l in enumerate(leaves) if np.size(l) > 0}
        try:
            restored = self.manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
            )["state"]
            host = [restored[f"{i:06d}"] if np.size(l) > 0 else np.zeros(np.shape(l), l.dtype)
                    for i, l in enumerate(leaves)]
            new_leaves = jax.device_put(host)
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {self.directory}/{step} is corrupt or incomplete: {e}") from e
        for a, b in zip(new_leaves, leaves):
            if np.shape(a) != np.shape(b) or a.dtype != b.dtype:
                raise CheckpointError(f"checkpoint {self.directory}/{step}: leaf shape/dtype mismatch")
        return jax.tree.unflatten(treedef, new_leaves), meta

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
