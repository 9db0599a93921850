"""Super-twisting current loop (paper Section III: STW for the iq and id loops).

Same structure as eq. (9) without the observer, for ``di/dt = -Rs/L i + u/L + d``:

    u = Rs i + L (k1 |e|^1/2 sign(e) + v),   v' = k2 sign(e),   e = i_ref - i.

The paper gives no gains. With ``C`` a bound on the derivative of the lumped
perturbation (A/s^2) the usual choice is ``k1 = 1.5 sqrt(C)``, ``k2 = 1.1 C``; the
defaults take ``C = 4e6 A/s^2`` (k1 = 3000, k2 = 4.4e6), fast enough for the current
loop to settle a 1 A command step in well under a millisecond at 20 kHz.
"""

from dataclasses import dataclass

import jax

from .._fast import computed_together, sign_and_root


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class STWGains:
    k1: jax.Array  # A^1/2 / s
    k2: jax.Array  # A / s^2


DEFAULTS = dict(k1=3000.0, k2=4.4e6)


def voltage(gains: STWGains, v, i_ref, i, Rs, L, period, eps=0.0):
    """Voltage command and next integral state ``v`` for one current-loop period.

    The two come out of one fused loop (`computed_together`), so that the error's sign
    and root are computed once for both (benchmarks/README.md, "Decisions")."""
    e = i_ref - i
    sgn, root = sign_and_root(e, eps)
    u = Rs * i + L * (gains.k1 * root + v)
    return computed_together(u, v + period * gains.k2 * sgn)
