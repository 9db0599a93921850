"""Speed devices: the few tricks XLA's CPU backend rewards, each behind one name.

The physics calls these by name and reads like its equations; the measurements behind
each device are in benchmarks/README.md. The package imports nothing else of jaxlos
but the XLA settings (`jaxlos._fast_cpu`), so any layer may use it (the loop's carried
sin/cos, which needs the plant, is `jaxlos._anchor`, built from `rotate`).

- `sin_cos`, `cbrt`, `log_positive`: vectorizable forms of libm functions (XLA's CPU
  backend calls scalar libm, which keeps the loop around them from vectorizing).
- `traced_once`: a function called many times per step (the libm forms, the plant's
  derivative at each RK4 stage) as one call in the caller's trace, traced once per
  argument shape.
- `rotate`, `sin_cos_near`: the (sin, cos) of an angle near one whose (sin, cos) is known.
- `sign_and_root`: a super-twisting law's ``sign(x)`` and ``|x|^(1/2) sign(x)`` from one
  reciprocal square root.
- `computed_together`: several values from one fused loop, so their shared work is done
  once.
"""

from ._fusion import computed_together as computed_together
from ._fusion import sign_and_root as sign_and_root
from ._libm import SMALL_ANGLE as SMALL_ANGLE
from ._libm import cbrt as cbrt
from ._libm import log_positive as log_positive
from ._libm import rotate as rotate
from ._libm import sin_cos as sin_cos
from ._libm import sin_cos_near as sin_cos_near
from ._trace import traced_once as traced_once
