"""jaxlos: a vectorized, differentiable simulator of a two-axis LOS stabilized platform.

The names here (``__all__``) are the public API. Plumbing shared by jaxlos' own commands
lives in `jaxlos.internal`, with no stability promise.
"""

from importlib import metadata as _metadata

from . import controllers as controllers
from . import fit as fit
from . import sweep as sweep
from ._config import ConfigError as ConfigError
from ._config import load_config as load_config
from ._config import merge as merge
from ._config import params_from_dict as params_from_dict
from ._config import read_toml as read_toml
from ._devices import map_variants as map_variants
from ._fast_cpu import SlowSettingsWarning as SlowSettingsWarning
from ._fast_cpu import use_fast_cpu as use_fast_cpu
from ._gimbal import joint_accelerations as joint_accelerations
from ._gimbal import kinetic_energy as kinetic_energy
from ._gimbal import pitch_acceleration as pitch_acceleration
from ._loop import LoopState as LoopState
from ._loop import SimResult as SimResult
from ._loop import StepInputs as StepInputs
from ._loop import StepOutputs as StepOutputs
from ._loop import finalize_metrics as finalize_metrics
from ._loop import init_metrics as init_metrics
from ._loop import init_state as init_state
from ._loop import make_step as make_step
from ._loop import simulate as simulate
from ._loop import simulate_batch as simulate_batch
from ._loop import step as step
from ._loop import step_inputs as step_inputs
from ._loop import update_metrics as update_metrics
from ._metrics import METRICS as METRICS
from ._metrics import SITE_METRICS as SITE_METRICS
from ._motor import Motor as Motor
from ._numerics import sign as sign
from ._numerics import spow as spow
from ._params import SITES as SITES
from ._params import Params as Params
from ._params import Smoothing as Smoothing
from ._params import cast as cast
from ._params import with_values as with_values
from ._resources import find_config as find_config
from ._resources import shipped_configs as shipped_configs
from ._sensitivity import sensitivity as sensitivity
from ._signals import Signal as Signal
from ._variants import batch as batch
from ._variants import load_batch as load_batch

__all__ = [
    # configs and parameters
    "ConfigError", "load_config", "load_batch", "params_from_dict", "read_toml", "merge",
    "find_config", "shipped_configs", "Params", "Smoothing", "Motor", "Signal", "SITES",
    "batch", "cast", "with_values",
    # simulation: the loop, its step and metrics
    "simulate", "simulate_batch", "map_variants", "sensitivity", "step", "make_step", "step_inputs",
    "init_state", "init_metrics", "update_metrics", "finalize_metrics", "LoopState",
    "SimResult", "StepInputs", "StepOutputs", "METRICS", "SITE_METRICS",
    # physics and numerics
    "joint_accelerations", "kinetic_energy", "pitch_acceleration", "sign", "spow",
    # speed
    "use_fast_cpu", "SlowSettingsWarning",
    # subpackages
    "controllers", "sweep",
]  # fmt: skip

try:
    __version__ = _metadata.version("jaxlos")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
