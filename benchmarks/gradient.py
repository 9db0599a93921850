"""Cost of a gradient through the simulator.

The objective: the batch mean of the steady RMS rate error of Case 2 with the six
SOSMC+FTDO gains (k1, k2, L, lambda0, lambda1, lambda2) shared by all variants, smooth
model (every ``[smoothing]`` width 1e-3), a 5 deg/s reference (at 60 deg/s the command
saturates for the whole short horizon and the gradient is zero). Its gradient:

- forward mode: ``jax.jacfwd`` (six tangents, memory flat in the horizon);
- reverse mode: ``jax.grad`` through ``simulate_batch(..., checkpoint=True)``; plain
  reverse mode (no checkpoint) as well where it fits in memory.

Each is timed against the forward objective alone (same batch, same horizon). Peak
memory is measured in a fresh process per configuration (peak RSS), next to what XLA's
buffer assignment plans (``compiled.memory_analysis()``): the peak resident memory while
the compiled gradient runs (sampled), the resident memory just before it (jax, the
compiled code, the inputs) and the whole process' peak (which compiling may set).
"""

import time

import numpy as np

from . import _harness as h

GAINS = ("k1", "k2", "L", "lambda0", "lambda1", "lambda2")
SITES = ("sliding", "ftdo_0", "ftdo_1", "ftdo_2", "stw_d", "stw_q")
OVERRIDES = {"smoothing": dict.fromkeys(SITES, 1e-3), "pitch.reference_deg_s": {"const": 5.0}}


def _objective(checkpoint):
    import jax.numpy as jnp

    import jaxlos

    def loss(theta, params):
        batch = params.sim.dt.shape[0]
        values = {
            f"pitch.gains.{g}": jnp.broadcast_to(theta[i], (batch,)) for i, g in enumerate(GAINS)
        }
        result = jaxlos.simulate_batch(jaxlos.with_values(params, values), checkpoint=checkpoint)
        return jnp.mean(result.metrics["pitch"]["rms_error_deg_s"])

    return loss


def _theta(params):
    import jax.numpy as jnp

    g = params.pitch.gains
    return jnp.asarray([np.asarray(getattr(g, name)) for name in GAINS], params.sim.dt.dtype)


def functions():
    """name -> jitted function of ``(theta, params)``."""
    import jax

    return {
        "forward": jax.jit(_objective(False)),
        "jacfwd": jax.jit(jax.jacfwd(_objective(False))),
        "reverse_checkpointed": jax.jit(jax.grad(_objective(True))),
        "reverse_plain": jax.jit(jax.grad(_objective(False))),
    }


def gradient_cost(batch=256, n_rate=1024, reps=5, plain_reverse=True):
    """Seconds and compile seconds of each function, ratios to the forward objective, and
    the agreement of forward and reverse mode.

    The functions are timed in rounds, and a ratio is the median over the rounds of the
    function's time over the forward objective's in the same round: this machine's speed
    moves by up to 20% from one minute to the next, and separate series would carry that
    into the ratio. In a round each function is called twice and the second call timed:
    the first call after plain reverse mode (which allocates and frees gigabytes) runs
    2.5x slower, measured, which is not the function's own cost."""
    import jax

    h.setup_jax("float64")
    params = h.load("case2", n_rate, "float64", OVERRIDES)
    pb = h.batched(params, batch)
    theta = _theta(params)
    out = dict(batch=batch, n_rate=n_rate, horizon_s=float(params.sim.horizon), functions={})
    compiled, values = {}, {}
    for name, fn in functions().items():
        if name == "reverse_plain" and not plain_reverse:
            continue
        compiled[name], compile_s = h.compile_timed(fn, theta, pb)
        values[name] = np.asarray(compiled[name](theta, pb))  # also the warm-up call
        out["functions"][name] = dict(compile_s=compile_s, samples=[])
    for _ in range(reps):
        for name, fn in compiled.items():
            jax.block_until_ready(fn(theta, pb))
            t0 = time.perf_counter()
            jax.block_until_ready(fn(theta, pb))
            out["functions"][name]["samples"].append(time.perf_counter() - t0)
    base = np.asarray(out["functions"]["forward"]["samples"])
    for rec in out["functions"].values():
        rec["seconds"] = float(np.median(rec["samples"]))
        rec["ratio_to_forward"] = float(np.median(np.asarray(rec["samples"]) / base))
    scale = np.max(np.abs(values["jacfwd"]))
    out["forward_vs_reverse_max_rel_diff"] = float(
        np.max(np.abs(values["jacfwd"] - values["reverse_checkpointed"])) / scale
    )
    out["gradient"] = values["jacfwd"].tolist()
    return out


def gradient_memory(mode, batch, n_rate, run=True):
    """In a fresh process: XLA's planned memory and, if ``run``, the peak RSS of one call."""
    h.setup_jax("float64")
    import jax

    params = h.load("case2", n_rate, "float64", OVERRIDES)
    pb = h.batched(params, batch)
    theta = _theta(params)
    fn = functions()[mode]
    compiled, compile_s = h.compile_timed(fn, theta, pb)
    ma = compiled.memory_analysis()
    out = dict(
        mode=mode, batch=batch, n_rate=n_rate, horizon_s=float(params.sim.horizon),
        compile_s=compile_s, xla_temp_bytes=int(ma.temp_size_in_bytes),
        xla_argument_bytes=int(ma.argument_size_in_bytes), rss_ready_bytes=h.current_rss_bytes(),
    )  # fmt: skip
    if run:
        t0 = time.perf_counter()
        with h.RssSampler() as rss:
            jax.block_until_ready(compiled(theta, pb))
        out["run_s"] = time.perf_counter() - t0
        out["run_peak_rss_bytes"] = rss.peak
        out["process_peak_rss_bytes"] = h.peak_rss_bytes()  # includes compiling
    return out
