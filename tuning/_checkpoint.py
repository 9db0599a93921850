"""Checkpoints of a tuning run: one ``.npz`` written atomically (arrays + a JSON meta),
stamped with the job's hash so ``--resume`` refuses a checkpoint of another job."""

import json
import zipfile
from pathlib import Path

import jax
import numpy as np

from jaxlos import ConfigError, write_npz

NAME = "checkpoint.npz"


def save(out, job, method: str, meta: dict, **arrays):
    meta = dict(meta, job_hash=job.hash, job=job.name, method=method)
    Path(out).mkdir(parents=True, exist_ok=True)
    write_npz(Path(out) / NAME, meta=np.asarray(json.dumps(meta)), **arrays)


def load(out, job, method: str, shapes: dict):
    """``(meta, arrays)`` of the checkpoint in ``out``, whose arrays must be those of
    ``shapes`` (name -> shape, None for any shape); errors name the file and key."""
    path = Path(out) / NAME
    if not path.is_file():
        raise ConfigError(path, "<file>", "a checkpoint to resume (run without --resume first)")
    try:
        with np.load(path) as f:
            arrays = {k: f[k] for k in f.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        # the file is left as it is: it may be all there is of a long run
        raise ConfigError(
            path, "<file>", f"a readable tuning checkpoint ({type(e).__name__}: {e}); the file "
            "is kept as it is: move it away, or pass --overwrite to start the job again",
        ) from None  # fmt: skip
    if meta.get("job_hash") != job.hash:
        raise ConfigError(
            path, "job_hash",
            f"a checkpoint of this job ('{job.name}' from {job.source}, hash {job.hash}); "
            "use another --out, or --overwrite to start again",
            f"{meta.get('job_hash')} (job '{meta.get('job')}')",
        )  # fmt: skip
    if meta.get("method") != method:
        raise ConfigError(path, "method", f"a checkpoint of --method {method}", meta.get("method"))
    for name, shape in shapes.items():
        want = "an array" if shape is None else f"an array of shape {tuple(shape)}"
        if name not in arrays:
            raise ConfigError(path, name, f"{want} (the checkpoint is damaged; --overwrite "
                              "starts the job again)", "missing")  # fmt: skip
        if shape is not None and arrays[name].shape != tuple(shape):
            raise ConfigError(path, name, f"{want} (the checkpoint is damaged; --overwrite "
                              "starts the job again)", f"shape {arrays[name].shape}")  # fmt: skip
    return meta, arrays


def tree_arrays(prefix: str, tree) -> dict:
    """Leaves of a pytree as ``{prefix.i: array}`` (PRNG keys as their key data)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return {f"{prefix}.{i}": np.asarray(_data(x)) for i, x in enumerate(leaves)}


def tree_shapes(prefix: str, tree) -> dict:
    """The names and shapes `tree_arrays` gives ``tree`` (abstract leaves suffice)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return {
        f"{prefix}.{i}": jax.eval_shape(jax.random.key_data, x).shape if _is_key(x) else x.shape
        for i, x in enumerate(leaves)
    }


def restore_tree(prefix: str, like, arrays: dict):
    """A pytree shaped as ``like`` with the leaves saved by `tree_arrays`."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    new = []
    for i, x in enumerate(leaves):
        saved = arrays[f"{prefix}.{i}"]
        if _is_key(x):
            new.append(jax.random.wrap_key_data(saved))
        else:
            new.append(jax.numpy.asarray(saved, dtype=jax.numpy.asarray(x).dtype))
    return jax.tree_util.tree_unflatten(treedef, new)


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _data(x):
    return jax.random.key_data(x) if _is_key(x) else x
