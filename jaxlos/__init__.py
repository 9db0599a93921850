"""jaxlos: a vectorized, differentiable simulator of a two-axis LOS stabilized platform."""

from importlib.metadata import PackageNotFoundError, version

from . import controllers as controllers
from . import fit as fit
from . import sweep as sweep
from ._config import ConfigError as ConfigError
from ._config import ConfigReader as ConfigReader
from ._config import load_config as load_config
from ._config import merge as merge
from ._config import params_from_dict as params_from_dict
from ._config import read_toml as read_toml
from ._config import set_key as set_key
from ._config import split_key as split_key
from ._devices import chunk_size as chunk_size
from ._devices import map_variants as map_variants
from ._devices import spread as spread
from ._fast_cpu import SlowSettingsWarning as SlowSettingsWarning
from ._fast_cpu import use_fast_cpu as use_fast_cpu
from ._gimbal import gimbal_rates as gimbal_rates
from ._gimbal import joint_accelerations as joint_accelerations
from ._gimbal import kinetic_energy as kinetic_energy
from ._gimbal import pitch_acceleration as pitch_acceleration
from ._io import atomic_write as atomic_write
from ._io import claim_out_dir as claim_out_dir
from ._io import write_json as write_json
from ._io import write_npz as write_npz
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
from ._sizes import MAX_VARIANT_STEPS as MAX_VARIANT_STEPS
from ._sizes import MAX_VARIANTS as MAX_VARIANTS
from ._sizes import SizeError as SizeError
from ._sizes import check_size as check_size
from ._variants import STRUCTURAL_KEYS as STRUCTURAL_KEYS
from ._variants import Chunk as Chunk
from ._variants import Draw as Draw
from ._variants import Group as Group
from ._variants import batch as batch
from ._variants import draw_values as draw_values
from ._variants import group_by_structure as group_by_structure
from ._variants import load_batch as load_batch
from ._variants import parse_draw as parse_draw
from ._variants import plan_chunks as plan_chunks
from ._variants import split_chunks as split_chunks

try:
    __version__ = version("jaxlos")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
