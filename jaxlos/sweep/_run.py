"""Running variants: chunks sized to a memory budget, the variant axis sharded over every
visible device, each finished chunk saved atomically so that ``resume`` runs only the rest.

Over several processes (``jaxlos sweep --processes N``, after `jax.distributed`'s
initialize), each process runs its share of the chunks on its own devices and process 0
gathers them and writes the files (`jaxlos.sweep._processes`).
"""

import contextlib
import json
import math
import sys
import time
import warnings
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from .. import _io, _sizes
from .._config import ConfigError
from .._devices import map_variants, variant_sharding
from .._loop import init_state, simulate
from .._metrics import METRICS, OBSERVER_METRICS
from .._variants import Chunk, plan_chunks
from ..controllers import CONTROLLERS
from . import _processes
from ._grid import Variants, build_variants
from ._spec import DEFAULT_BUDGET_GB, DEFAULT_CHUNK, SweepSpec, load_spec

# Measured with `memory_analysis()` of compiled chunks (benchmarks/bench_sweep.py): device
# bytes per variant are 1.3-1.6 x (params + loop state); 3 leaves room for the chunk's
# host-side copy and for loops with more axes or a delay line.
BYTES_FACTOR = 3.0
_COMPILED: dict = {}  # (structure, shapes, dtypes, devices) -> compiled chunk function


@dataclass
class SweepResult:
    table: dict  # column -> numpy array, one row per variant
    summary: dict
    out: Path | None


def float_dtype(spec_dtype, source="<spec>"):
    """The numpy dtype of a run: the spec's, or JAX's default float."""
    if spec_dtype is None:
        return np.dtype(jnp.zeros(()).dtype)
    if spec_dtype == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError(
            source,
            "dtype",
            "'float32', or float64 with JAX's x64 mode on "
            "(set JAX_ENABLE_X64=1 in the environment)",
            spec_dtype,
        )
    return np.dtype(spec_dtype)


def _host(x, dtype):
    x = np.asarray(x)
    if np.issubdtype(x.dtype, np.floating):
        return x.astype(dtype, copy=False)
    return x.astype(jax.dtypes.canonicalize_dtype(x.dtype), copy=False)


def variant_bytes(params, dtype) -> int:
    """Estimated device bytes per variant of a batched `Params` (see `BYTES_FACTOR`)."""
    one = jax.tree_util.tree_map(lambda x: _host(np.asarray(x)[0], dtype), params)
    p_bytes = sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(one))
    state = jax.eval_shape(init_state, one)
    s_bytes = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state))
    m_bytes = len(one.axes) * len(METRICS) * np.dtype(dtype).itemsize
    return int(BYTES_FACTOR * (p_bytes + s_bytes) + m_bytes)


def default_chunk(devices) -> int:
    """Variants per chunk when the spec gives no ``chunk_size`` (the budget may lower it)."""
    per_device = DEFAULT_CHUNK["cpu" if devices[0].platform == "cpu" else "other"]
    return per_device * len(devices)


def shared_leaves(params):
    """Per leaf of a batched `Params`: True where every variant holds the same value.

    Such a leaf (a disturbance or plant value the sweep does not vary) is passed once and
    vmapped with ``in_axes=None``, so what depends only on it, such as the base-motion and
    load sinusoids of every RK4 stage, is computed once per step for the whole chunk
    instead of once per variant (benchmarks/README.md has the measured effect). With one
    variant nothing is shared (vmap needs a mapped argument)."""
    n = len(jax.tree_util.tree_leaves(params)[0])
    return jax.tree_util.tree_map(
        lambda x: n > 1 and bool(np.all(np.asarray(x) == np.asarray(x)[:1])), params
    )


def _metrics_only(params):
    return simulate(params).metrics


def _compile(example, sharding, devices, shared):
    """The chunk function for arrays shaped like ``example`` (``shared`` leaves without
    the variant axis, replicated), compiled once per process."""
    leaves, treedef = jax.tree_util.tree_flatten(example)
    key = (
        treedef,
        tuple((x.shape, x.dtype.str) for x in leaves),
        tuple(jax.tree_util.tree_leaves(shared)),
        tuple(d.id for d in devices),
    )
    if key not in _COMPILED:
        shardings = _leaf_shardings(sharding, shared)
        abstract = jax.tree_util.tree_map(
            lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), example, shardings
        )
        axes = jax.tree_util.tree_map(lambda s: None if s else 0, shared)
        fn = jax.jit(
            lambda params: map_variants(_metrics_only, params, axes),
            in_shardings=(shardings,),
            out_shardings=sharding,
        )
        _COMPILED[key] = fn.lower(abstract).compile()
    return _COMPILED[key]


def _chunk_host(params, rows_lo, rows_hi, size, dtype, shared):
    def take(x, s):
        if s:
            return _host(np.asarray(x[0]), dtype)
        y = np.asarray(x[rows_lo:rows_hi])
        if len(y) < size:  # pad with the last variant: a real, finite run
            y = np.concatenate([y, np.repeat(y[-1:], size - len(y), axis=0)])
        return _host(y, dtype)

    return jax.tree_util.tree_map(take, params, shared)


def _leaf_shardings(sharding, shared):
    """Per leaf: split over the devices, or replicated on each for a ``shared`` one."""
    replicated = NamedSharding(sharding.mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda s: replicated if s else sharding, shared)


def _to_devices(host, sharding, shared):
    return jax.tree_util.tree_map(
        lambda a, sh: jax.make_array_from_callback(a.shape, sh, lambda idx: a[idx]),
        host,
        _leaf_shardings(sharding, shared),
    )


def _fetch(x):
    if jax.process_count() > 1 and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def metric_names(axes, controllers) -> list:
    """Metric columns ``axis.metric`` in METRICS order (observer metrics when any
    controller has an observer)."""
    observer = any(CONTROLLERS[c].has_observer for c in controllers)
    names = [m for m in METRICS if observer or m not in OBSERVER_METRICS]
    return [f"{a}.{m}" for a in axes for m in names]


def run_chunk(compiled, params, chunk: Chunk, dtype, sharding, shared, host=None) -> dict:
    """Metrics of one chunk: ``axis.metric`` -> array of ``hi - lo`` values (``host``: the
    chunk's arrays, if already built)."""
    if host is None:
        host = _chunk_host(params, chunk.lo, chunk.hi, chunk.size, dtype, shared)
    out = compiled(_to_devices(host, sharding, shared))
    n = chunk.hi - chunk.lo
    return {f"{a}.{m}": _fetch(v)[:n] for a, metrics in out.items() for m, v in metrics.items()}


def run_batch(
    params,
    memory_budget_gb=DEFAULT_BUDGET_GB,
    chunk_size=None,
    devices=None,
    dtype=None,
    progress=False,
) -> dict:
    """Metrics of a batched `Params` (one compiled structure), chunked and sharded like
    a sweep: ``axis.metric`` -> numpy array over the batch."""
    devices = list(devices or jax.devices())
    dtype = np.dtype(dtype or jnp.zeros(()).dtype)
    n = len(jax.tree_util.tree_leaves(params)[0])
    chunks = plan_chunks(
        [n],
        [variant_bytes(params, dtype)],
        memory_budget_gb * 1e9,
        chunk_size or default_chunk(devices),
        len(devices),
    )
    sharding = variant_sharding(devices)
    shared = shared_leaves(params)
    out = {}
    for chunk in _progress(chunks, progress, "batch"):
        host = _chunk_host(params, chunk.lo, chunk.hi, chunk.size, dtype, shared)
        compiled = _compile(host, sharding, devices, shared)
        for k, v in run_chunk(compiled, params, chunk, dtype, sharding, shared, host).items():
            out.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in out.items()}


def _progress(items, enabled, desc, initial=0, total=None):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="chunk", initial=initial, total=total, file=sys.stderr)


# -- a whole sweep ----------------------------------------------------------------------


def _chunk_path(out, index):
    return Path(out) / "chunks" / f"chunk_{index:05d}.npz"


def _load_chunk(path, spec_hash, rows, columns):
    """``(metrics, why)``: the chunk's saved metrics, or None and why not ("missing",
    "damaged": truncated, emptied, garbled, of another plan, or without the ``columns``
    every chunk has). Such a chunk is run again."""
    if not Path(path).exists():
        return None, "missing"
    try:
        with np.load(path) as z:
            if str(z["spec_hash"]) != spec_hash or not np.array_equal(z["rows"], rows):
                return None, "damaged"
            got = {k: z[k] for k in z.files if k not in ("spec_hash", "rows")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None, "damaged"
    if not set(columns) <= set(got) or any(np.shape(v) != (len(rows),) for v in got.values()):
        return None, "damaged"
    return got, "ok"


def _manifest(spec, variants, chunks, budget, n_dev):
    return dict(
        spec_hash=spec.hash,
        name=spec.name,
        spec=spec.source,
        config=spec.config_source,
        variants=variants.n,
        memory_budget_gb=budget,
        devices=n_dev,
        chunks=[[c.index, c.group, c.lo, c.hi, c.size] for c in chunks],
    )


def _resume_plan(out: Path, spec: SweepSpec, variants):
    """The chunks of the sweep that made ``out`` (None for a fresh folder)."""
    path = out / "sweep.json"
    if not path.exists():
        if out.exists() and _io.entries(out):
            raise ConfigError(
                spec.source,
                "--resume",
                f"an output folder made by 'jaxlos sweep'; {out} has no sweep.json",
            )
        return None

    def damaged(e):
        return ConfigError(
            path, "<file>", f"the sweep.json that 'jaxlos sweep' writes ({type(e).__name__}: "
            f"{e}); use another --out, or --overwrite to start again",
        )  # fmt: skip

    try:
        manifest = json.loads(path.read_text())
        manifest.get("spec_hash")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as e:
        raise damaged(e) from None
    if manifest.get("spec_hash") != spec.hash:
        raise ConfigError(
            spec.source,
            "--resume",
            f"the output of this same spec; {out} was made by a different sweep spec "
            f"({manifest.get('spec')}, hash {str(manifest.get('spec_hash'))[:12]} != "
            f"{spec.hash[:12]}): use another --out, or --overwrite to start again",
        )
    try:
        chunks = [Chunk(*c) for c in manifest["chunks"]]
    except (KeyError, TypeError) as e:
        raise damaged(e) from None
    sizes = [len(g.rows) for g in variants.groups]
    if sum(c.hi - c.lo for c in chunks) != variants.n or max(c.group for c in chunks) >= len(sizes):
        raise ConfigError(spec.source, "--resume", f"a consistent {path}")
    return chunks, manifest


def run_sweep(
    spec,
    out=None,
    resume=False,
    overwrite=False,
    memory_budget_gb=None,
    devices=None,
    progress=True,
    plots=True,
    on_chunk=None,
    allow_large=False,
) -> SweepResult:
    """Run a sweep: every variant's metrics as a table (and files under ``out``).

    Args:
        spec: a `SweepSpec` or the path of a spec TOML file.
        out: output folder (None: nothing written, nothing resumed).
        resume: keep the chunks already in ``out`` (same spec only) and run the rest.
        overwrite: replace the files of an existing ``out``.
        memory_budget_gb: per device; overrides the spec's.
        devices: the devices to shard over (default: all visible).
        on_chunk: called as ``on_chunk(chunk_index)`` after each chunk is saved.
        allow_large: run past the size limits of `jaxlos._sizes`.
    Returns:
        `SweepResult` (``table``: column -> numpy array; ``summary``; ``out``).
    """
    t_start = time.perf_counter()
    spec = load_spec(spec, allow_large=allow_large) if not isinstance(spec, SweepSpec) else spec
    dtype = float_dtype(spec.dtype, spec.source)
    variants = build_variants(spec)  # every check happens here, before any compile
    _sizes.check_sweep(spec, variants, dtype, allow_large)
    if dtype == np.float32:
        from ..commands import check_float32

        check_float32({g: grp.params for g, grp in enumerate(variants.groups)}, spec.source)
    multi = jax.process_count() > 1
    if multi and out is None:
        raise ConfigError(spec.source, "--out", "an output folder every process can read "
                          "(a sweep over processes gathers its chunks there)")  # fmt: skip
    # over processes, each runs whole chunks on its own devices (no collectives)
    devices = list(devices or (jax.local_devices() if multi else jax.devices()))
    n_dev = len(devices)
    budget = float(memory_budget_gb or spec.memory_budget_gb)
    if budget <= 0:
        raise ConfigError(spec.source, "memory_budget_gb", "a number > 0", budget)
    per_variant = [variant_bytes(g.params, dtype) for g in variants.groups]
    sizes = [len(g.rows) for g in variants.groups]
    cap = spec.chunk_size or default_chunk(devices)
    chunks = plan_chunks(sizes, per_variant, budget * 1e9, cap, n_dev, spec.source)
    writer = out is not None and jax.process_index() == 0
    # Process 0 alone holds the folder's lock and writes its files; the others save only
    # the chunks they run.
    claim = contextlib.nullcontext((out, None))
    try:
        if writer:
            if resume:  # refuse another spec's folder before making anything
                _resume_plan(Path(out), spec, variants)
            claim = _io.claim_out_dir(out, overwrite=overwrite, resume=resume)
        with claim as (_, lock):
            return _sweep(spec, variants, chunks, out, resume, writer, devices, dtype, budget,
                          per_variant, progress, plots, on_chunk, t_start, lock)  # fmt: skip
    except BaseException as e:
        if multi:  # so that no other process waits for this one
            _processes.failed(_processes.namespace(spec), e)
        raise


def _sweep(spec, variants, chunks, out, resume, writer, devices, dtype, budget, per_variant,
           progress, plots, on_chunk, t_start, lock) -> SweepResult:  # fmt: skip
    n_dev = len(devices)
    done, results, diverged = set(), {}, 0  # results: column -> array over all variants
    damaged = []  # chunks found damaged on resume, run again
    ns = _processes.namespace(spec)
    if out is not None:
        out = Path(out)
        if not writer:  # process 0 first cleans the folder and writes sweep.json
            _processes.wait_setup(ns)
        if resume:
            previous = _resume_plan(out, spec, variants)
            if previous is not None:
                chunks = previous[0]
        if writer and not resume:
            for old in (out / "chunks").glob("chunk_*.npz"):
                old.unlink()  # --overwrite: nothing of an earlier sweep is kept
        if writer:
            (out / "chunks").mkdir(exist_ok=True)
            _io.write_json(out / "sweep.json", _manifest(spec, variants, chunks, budget, n_dev))
            _processes.tell(f"{ns}/setup", "ok")
        if resume:
            columns = ["diverged", *(f"{a}.rms_error_deg_s" for a in variants.axes)]
            for c in chunks:
                got, why = _load_chunk(
                    _chunk_path(out, c.index), spec.hash, _rows(variants, c), columns
                )
                if got is not None:
                    done.add(c.index)
                    _store(results, _rows(variants, c), got, variants.n)
                    diverged += int(np.sum(got["diverged"]))
                elif why == "damaged":
                    damaged.append(c.index)

    sharding = variant_sharding(devices)
    shared = [shared_leaves(g.params) for g in variants.groups]
    compiled, compile_s, run_s, steps_run = {}, 0.0, 0.0, 0
    memory = {}
    todo = _processes.share(chunks, done)
    bar = _progress(todo, progress, spec.name, initial=len(done), total=len(chunks))
    for c in bar:
        g = variants.groups[c.group]
        # a resumed plan may come from a run on another number of devices
        c = replace(c, size=-(-c.size // n_dev) * n_dev)
        if c.group not in compiled:
            t0 = time.perf_counter()
            example = _chunk_host(g.params, c.lo, c.lo + 1, c.size, dtype, shared[c.group])
            compiled[c.group] = _compile(example, sharding, devices, shared[c.group])
            compile_s += time.perf_counter() - t0
            memory[c.group] = _check_memory(compiled[c.group], budget, spec.source)
        t0 = time.perf_counter()
        metrics = run_chunk(compiled[c.group], g.params, c, dtype, sharding, shared[c.group])
        run_s += time.perf_counter() - t0
        steps_run += (c.hi - c.lo) * g.steps
        metrics["diverged"] = np.any([metrics[f"{a}.diverged"] for a in variants.axes], axis=0)
        _store(results, _rows(variants, c), metrics, variants.n)
        diverged += int(np.sum(metrics["diverged"]))
        if progress:
            bar.set_postfix(diverged=diverged)
        if out is not None:
            _io.write_npz(
                _chunk_path(out, c.index),
                spec_hash=np.asarray(spec.hash),
                rows=_rows(variants, c),
                **metrics,
            )
        if on_chunk is not None:
            on_chunk(c.index)

    if jax.process_count() > 1:
        _processes.tell(f"{ns}/done/{jax.process_index()}", "ok")
        if not writer:
            return SweepResult(None, _share_summary(spec, chunks, todo, compile_s, run_s,
                                                     steps_run, devices, t_start), out)  # fmt: skip
        diverged += _gather(spec, variants, chunks, done, todo, out, results, ns)
    table = _table(variants, results)
    controllers = list(dict.fromkeys(variants.columns["controller"].tolist()))
    summary = dict(
        name=spec.name,
        spec=spec.source,
        config=spec.config_source,
        spec_hash=spec.hash,
        variants=variants.n,
        diverged=int(np.sum(table["diverged"])),
        diverged_by_controller={
            c: int(np.sum(table["diverged"][table["controller"] == c])) for c in controllers
        },
        groups=[
            dict(
                controller=g.params.pitch.controller,
                fixed=g.fixed,
                variants=len(g.rows),
                steps_per_variant=g.steps,
                bytes_per_variant_estimate=per_variant[i],
                compiled_bytes_per_device=memory.get(i),
            )
            for i, g in enumerate(variants.groups)
        ],
        chunks=len(chunks),
        chunk_variants=sorted({c.hi - c.lo for c in chunks}, reverse=True)[:3],
        chunks_resumed=len(done),
        chunks_run=len(chunks) - len(done),
        chunks_run_here=len(todo),
        chunks_damaged_rerun=damaged,
        lock_taken_over_from_pid=getattr(lock, "stale_pid", None),
        dtype=dtype.name,
        memory_budget_gb_per_device=budget,
        devices=[str(d) for d in devices],
        device_count=n_dev,
        process_count=jax.process_count(),
        compile_s=compile_s,
        run_s=run_s,
        variant_steps_run=steps_run,
        variant_steps_per_s=(steps_run / run_s) if run_s > 0 else None,
    )
    if writer:
        from ._table import write_table

        write_table(out, table)
        if plots:
            from ._plots import make_plots

            summary["pictures"] = [p.name for p in make_plots(spec, variants, table, out)]
    summary["wall_s"] = time.perf_counter() - t_start
    if writer:
        _io.write_json(out / "summary.json", summary)
    return SweepResult(table, summary, out)


def _gather(spec, variants, chunks, done, mine, out, results, ns) -> int:
    """Process 0: once every other process is done, read the chunks they saved into
    ``results``; returns their diverged count."""
    for q in range(1, jax.process_count()):
        _processes.wait_done(ns, q, out)
    ran_here = {c.index for c in mine}
    columns = ["diverged", *(f"{a}.rms_error_deg_s" for a in variants.axes)]
    diverged = 0
    for c in chunks:
        if c.index in done or c.index in ran_here:
            continue
        path = _chunk_path(out, c.index)
        got, why = _load_chunk(path, spec.hash, _rows(variants, c), columns)
        if got is None:
            raise _processes.ProcessError(
                f"{path}: {why} though process {c.index % jax.process_count()} said it was "
                "saved; run the same command again with --resume"
            )
        _store(results, _rows(variants, c), got, variants.n)
        diverged += int(np.sum(got["diverged"]))
    return diverged


def _share_summary(spec, chunks, mine, compile_s, run_s, steps_run, devices, t_start) -> dict:
    """What a process other than 0 did (process 0's summary.json has the whole sweep)."""
    return dict(
        name=spec.name, process=jax.process_index(), process_count=jax.process_count(),
        chunks=len(chunks), chunks_run_here=len(mine), compile_s=compile_s, run_s=run_s,
        variant_steps_run=steps_run, devices=[str(d) for d in devices],
        wall_s=time.perf_counter() - t_start,
    )  # fmt: skip


def _rows(variants: Variants, c: Chunk):
    return variants.groups[c.group].rows[c.lo : c.hi]


def _check_memory(compiled, budget_gb, source):
    try:
        ma = compiled.memory_analysis()
        used = ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
    except (AttributeError, NotImplementedError, RuntimeError):
        return None
    if used > budget_gb * 1e9:
        warnings.warn(
            f"{source}: a compiled chunk needs {used / 1e9:.3g} GB per device, over the "
            f"memory budget of {budget_gb:g} GB; lower chunk_size",
            stacklevel=3,
        )
    return int(used)


def _store(results: dict, rows, metrics: dict, n: int):
    """Write one chunk's metrics into the whole-sweep columns (made on first use)."""
    for k, v in metrics.items():
        if k not in results:
            results[k] = np.full(n, False if v.dtype == bool else np.nan, dtype=v.dtype)
        results[k][rows] = v


def _table(variants: Variants, results: dict) -> dict:
    """The inputs columns, then the metrics in METRICS order, then ``diverged``."""
    table = dict(variants.columns)
    controllers = list(dict.fromkeys(variants.columns["controller"].tolist()))
    for k in metric_names(variants.axes, controllers):
        # NaN for an observer metric where no group has an observer
        table[k] = results[k] if k in results else np.full(variants.n, np.nan)
    table["diverged"] = results["diverged"]
    return table


__all__ = ["run_sweep", "run_batch", "SweepResult", "variant_bytes"]
