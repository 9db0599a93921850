"""Gain tuning for jaxlos: differentiate through the smoothed simulator (optax), or run
CMA-ES, robustly over scenario variants; evaluate on held-out variants, exact model.

``jaxlos tune [JOB]`` runs a job file (``configs/tune_default.toml`` by default).
"""

from ._aggregate import aggregate as aggregate
from ._aggregate import cvar as cvar
from ._aggregate import mean as mean
from ._aggregate import smooth_max as smooth_max
from ._grad import Evaluator as Evaluator
from ._grad import exact as exact
from ._grad import with_widths as with_widths
from ._job import DEFAULT_JOB as DEFAULT_JOB
from ._job import Job as Job
from ._job import load_job as load_job
from ._job import parse_job as parse_job
from ._params import TunedGains as TunedGains
from ._problem import Problem as Problem
from ._problem import prepare as prepare
from ._train import Result as Result
from ._tune import tune as tune
