"""Vectorizable transcendentals: ``sin_cos``, ``cbrt``, ``log_positive``, and rotations.

XLA's CPU backend lowers sin, cos, cbrt and log to scalar libm calls, which also keep
LLVM from vectorizing the fused loop around them. These are plain multiply-adds and
selects that XLA fuses and vectorizes over the batch; they agree with libm to 1-2 ulp.
Derivatives are the analytic ones.
"""

import math

import jax
import jax.numpy as jnp
from jax import lax

from ._trace import traced_once

# fdlibm's __kernel_sin / __kernel_cos minimax coefficients on |r| <= pi/4 (float64) ...
_SIN64 = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_COS64 = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)
# ... and Cephes' sinf / cosf ones (float32).
_SIN32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
# musl cbrt's polynomial for the first refinement.
_CBRT64 = (
    1.87595182427177009643,
    -1.88497979543377169875,
    1.621429720105354466140,
    -0.758397934778766047437,
    0.145996192886612446982,
)
# pi/2 split in parts (Cody-Waite): q * part is exact for the quadrant counts q in use, so
# the reduced argument keeps full precision for |x| up to ~1e6 (float64) / ~1e3 (float32).
_PIO2_64 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624879595063154e-21)
_PIO2_32 = (1.5703125, 4.8351287841796875e-4, 3.1385570764541626e-07, 6.0771006282767104e-11)


def _horner(z, coefs):
    acc = coefs[-1]
    for c in coefs[-2::-1]:
        acc = c + z * acc
    return acc


def _kernel_sin_cos(r):
    """``(sin r, cos r)`` for ``|r| <= pi/4``: the polynomials alone, no range reduction."""
    z = r * r
    if r.dtype == jnp.float64:
        sin_r = r + r * z * _horner(z, _SIN64)
        hz = 0.5 * z  # fdlibm's cancellation-free 1 - z/2 + ...
        w = 1.0 - hz
        cos_r = w + (((1.0 - w) - hz) + z * z * _horner(z, _COS64))
    else:
        sin_r = r + r * z * _horner(z, _SIN32)
        cos_r = 1.0 - 0.5 * z + z * z * _horner(z, _COS32)
    return sin_r, cos_r


@jax.custom_jvp
@traced_once
def sin_cos(x):
    """``(sin(x), cos(x))``, vectorizable (see above); exact derivatives."""
    f64 = x.dtype == jnp.float64
    q = jnp.floor(x * (2.0 / math.pi) + 0.5)  # nearest quadrant (jnp.round is a libm call)
    r = x
    for part in _PIO2_64 if f64 else _PIO2_32:
        r = r - q * part  # |r| <= pi/4 at the end
    sin_r, cos_r = _kernel_sin_cos(r)
    n = q - 4.0 * jnp.floor(0.25 * q)  # quadrant mod 4 (exact in floating point)
    odd = (n == 1.0) | (n == 3.0)
    sin = jnp.where(odd, cos_r, sin_r)
    cos = jnp.where(odd, sin_r, cos_r)
    return jnp.where(n >= 2.0, -sin, sin), jnp.where((n == 1.0) | (n == 2.0), -cos, cos)


@sin_cos.defjvp
def _sin_cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    sin, cos = sin_cos(x)
    return (sin, cos), (cos * dx, -sin * dx)


# Angles near an angle whose (sin, cos) is known: most of `sin_cos`' cost is its range
# reduction, so the loop rotates a known pair by a small offset instead (`anchor`).

SMALL_ANGLE = 1.0 / 16.0  # |offset| (rad) up to which `sin_cos_near` is exact to rounding
# Taylor coefficients of (sin d - d) / d^3 and (cos d - 1 + d^2/2) / d^4 in z = d^2. At
# |d| = 1/16 the first omitted terms are d^9/9! = 4e-17 and d^10/10! = 3e-19 (float64),
# d^5/5! = 8e-9 and d^6/6! = 8e-11 (float32): below half an ulp of the rotated result.
_SMALL_SIN64 = (-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0)
_SMALL_COS64 = (1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0)
_SMALL_SIN32 = (-1.0 / 6.0,)
_SMALL_COS32 = (1.0 / 24.0,)


def _small_sin_cos(d):
    """``(sin d, cos d - 1)`` for ``|d| <= SMALL_ANGLE``, from their Taylor series."""
    z = d * d
    f64 = d.dtype == jnp.float64
    sin_d = d + d * z * _horner(z, _SMALL_SIN64 if f64 else _SMALL_SIN32)
    cos_m1 = z * (z * _horner(z, _SMALL_COS64 if f64 else _SMALL_COS32) - 0.5)
    return sin_d, cos_m1


def rotate(sc, sc_delta):
    """``(sin(a + d), cos(a + d))`` from ``sc = (sin a, cos a)``, ``sc_delta = (sin d, cos d)``."""
    (s, c), (sd, cd) = sc, sc_delta
    return s * cd + c * sd, c * cd - s * sd


@jax.custom_jvp
@traced_once
def sin_cos_near(x, x0, sc0):
    """``(sin x, cos x)`` from ``sc0 = sin_cos(x0)``, for ``x`` within `SMALL_ANGLE` of ``x0``.

    The offset ``d = x - x0`` goes through a short Taylor series, then angle addition
    (``sin x = s0 + (c0 sin d + s0 (cos d - 1))``, which keeps the small correction
    apart): 1-2 ulp for ``|d| <= 1/16``. Beyond that the error grows as ``d^9 / 9!``
    (float64: 1e-11 at 1/4 rad, 5e-9 at 1/2). The loop's offsets are a joint rate times
    at most one current-loop period: 1/16 rad is 3600 deg/s over a 300 us period, past
    the rate at which a run is flagged as diverged. Exact derivatives, as `sin_cos`.
    """
    (s0, c0), (sd, cm1) = sc0, _small_sin_cos(x - x0)
    return s0 + (c0 * sd + s0 * cm1), c0 + (c0 * cm1 - s0 * sd)


@sin_cos_near.defjvp
def _sin_cos_near_jvp(primals, tangents):
    # sin x does not depend on the anchor x0 (whose sin_cos is sc0): only dx counts.
    x, x0, sc0 = primals
    dx = tangents[0]
    sin, cos = sin_cos_near(x, x0, sc0)
    return (sin, cos), (cos * dx, -sin * dx)


_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10  # hi: 32 bits


@traced_once
def log_positive(x):
    """Natural log of a positive, normal, finite ``x``, vectorizable (XLA's CPU ``log`` is
    a scalar libm call): ``x = 2^e m`` with ``m`` in [sqrt(1/2), sqrt(2)), then
    ``log m = 2 atanh(s)``, ``s = (m - 1) / (m + 1)``, ``|s| <= 0.172``, from its series
    (to s^21 in float64, s^11 in float32: the first omitted terms are below half an ulp).
    1-2 ulp against libm; no derivative rule (the noise draws need none)."""
    f64 = x.dtype == jnp.float64
    utype, mbits, bias = (jnp.uint64, 52, 1023) if f64 else (jnp.uint32, 23, 127)
    bits = lax.bitcast_convert_type(x, utype)
    e = lax.shift_right_logical(bits, utype(mbits)).astype(x.dtype) - bias
    mantissa = (bits & utype((1 << mbits) - 1)) | (utype(bias) << utype(mbits))
    m = lax.bitcast_convert_type(mantissa, x.dtype)  # in [1, 2)
    big = m > math.sqrt(2.0)
    m = jnp.where(big, 0.5 * m, m)
    e = jnp.where(big, e + 1.0, e)
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    terms = 10 if f64 else 5
    series = _horner(z, tuple(1.0 / (2 * k + 3) for k in range(terms)))  # 1/3, 1/5, ...
    log_m = 2.0 * s + 2.0 * s * z * series
    if f64:
        return e * _LN2_HI + (log_m + e * _LN2_LO)
    return e * math.log(2.0) + log_m


@jax.custom_jvp
@traced_once
def cbrt(x):
    """Real cube root, vectorizable: musl's cbrt (bit-level first guess, polynomial, one
    Newton step) in float64; a bit-level guess and Halley steps in float32. Exact
    derivative ``1 / (3 cbrt(x)^2)``."""
    a = jnp.abs(x)
    f64 = x.dtype == jnp.float64
    # 0, subnormals (flushed to zero by XLA on CPU anyway), inf and nan return x itself.
    special = (a < jnp.finfo(x.dtype).tiny) | ~jnp.isfinite(a)
    a = jnp.where(special, 1.0, a)
    if f64:  # musl's cbrt, step by step
        hi = lax.shift_right_logical(lax.bitcast_convert_type(a, jnp.uint64), jnp.uint64(32))
        hi = lax.shift_right_logical(hi * jnp.uint64(0xAAAAAAAB), jnp.uint64(33))  # hi // 3
        hi = hi + jnp.uint64(715094163)
        t = lax.bitcast_convert_type(lax.shift_left(hi, jnp.uint64(32)), jnp.float64)
        r = (t * t) * (t / a)  # polynomial step to ~23 bits
        t = t * (_horner(r, _CBRT64[:3]) + ((r * r) * r) * _horner(r, _CBRT64[3:]))
        bits = lax.bitcast_convert_type(t, jnp.uint64)
        t = lax.bitcast_convert_type(  # round to 22 bits so that t * t is exact
            (bits + jnp.uint64(0x80000000)) & jnp.uint64(0xFFFFFFFFC0000000), jnp.float64
        )
        r = (a / (t * t) - t) / (t + t + a / (t * t))  # one Newton step, to ~0.67 ulp
        t = t + t * r
    else:
        bits = lax.bitcast_convert_type(a, jnp.uint32) // 3 + jnp.uint32(709958130)
        t = lax.bitcast_convert_type(bits, jnp.float32)
        for _ in range(2):  # Halley steps: ~5% -> ~1e-4 -> below float32 resolution
            t3 = t * t * t
            t = t * ((t3 + a + a) / (t3 + t3 + a))
        t = t - (t * t * t - a) / (3.0 * t * t)  # a Newton step: 3 ulp -> 1 ulp
    return jnp.where(special, x, jnp.where(x < 0, -t, t))


@cbrt.defjvp
def _cbrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = cbrt(x)
    return y, dx * ((1.0 / 3.0) * lax.integer_pow(y, -2))
