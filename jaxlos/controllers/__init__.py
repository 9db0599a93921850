"""Rate-loop controllers (one file each) and the STW current loop.

To add a controller: write ``_name.py`` with its gains, ``init``, ``step`` and its
`Controller` entry (defaults, label, colour), and add one line to ``CONTROLLERS``. Code
outside the package adds one with `register`; `saturate` and `integrate_conditionally`
are the shared pieces a step uses. Configs, sweeps, tuning jobs and figures read names,
labels and colours from here only.
"""

import zlib

from . import _ftdo as ftdo
from . import _stw as stw
from ._base import Controller as Controller
from ._base import RateMeasurement as RateMeasurement
from ._base import integrate_conditionally as integrate_conditionally
from ._base import saturate as saturate
from ._ftc import FTC
from ._ftc import FTCGains as FTCGains
from ._pid import PID
from ._pid import PIDGains as PIDGains
from ._smc import SMC
from ._smc import SMCGains as SMCGains
from ._sosmc_ftdo import SOSMC_FTDO
from ._sosmc_ftdo import SOSMCGains as SOSMCGains
from ._stw import STWGains as STWGains

CONTROLLERS: dict[str, Controller] = {
    "pid": PID,
    "smc": SMC,
    "ftc": FTC,
    "sosmc_ftdo": SOSMC_FTDO,
}

# For controllers that declare no colour; none of these is taken by the paper's four.
FALLBACK_COLORS = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def register(name: str, controller: Controller) -> Controller:
    """Add a rate controller to `CONTROLLERS` under ``name`` (its ``pitch.controller``
    value in configs); ``del CONTROLLERS[name]`` removes it again."""
    if not isinstance(controller, Controller):
        raise TypeError(f"register({name!r}, ...): expected a Controller entry, got {controller!r}")
    if not name.isidentifier():
        raise ValueError(f"register({name!r}, ...): a controller name is an identifier")
    if name in CONTROLLERS:
        raise ValueError(f"register({name!r}, ...): a controller of that name is registered")
    CONTROLLERS[name] = controller
    return controller


def label_of(name: str) -> str:
    """How figures and tables name controller ``name`` (its registry name by default)."""
    entry = CONTROLLERS.get(name)
    return entry.label if entry is not None and entry.label else name


def color_of(name: str) -> str:
    """Matplotlib colour of controller ``name``: its own, else one from `FALLBACK_COLORS`
    (by its place among the registered controllers without one, so that two such never
    share a colour while there are colours left; stable for names no longer registered)."""
    entry = CONTROLLERS.get(name)
    if entry is not None and entry.color:
        return entry.color
    plain = [n for n, c in CONTROLLERS.items() if not c.color]
    k = plain.index(name) if name in plain else zlib.crc32(name.encode())
    return FALLBACK_COLORS[k % len(FALLBACK_COLORS)]


__all__ = [
    "CONTROLLERS",
    "FALLBACK_COLORS",
    "Controller",
    "register",
    "label_of",
    "color_of",
    "RateMeasurement",
    "saturate",
    "integrate_conditionally",
    "PIDGains",
    "SMCGains",
    "FTCGains",
    "SOSMCGains",
    "STWGains",
    "ftdo",
    "stw",
]
