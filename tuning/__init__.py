"""Gain tuning for jaxlos: differentiate through the smoothed simulator (optax), or run
CMA-ES, robustly over scenario variants; evaluate on held-out variants, exact model.

``jaxlos tune [JOB]`` runs a job file (``configs/tune_default.toml`` by default).

The flow, top to bottom (`_tune.tune` runs it in this order):

- job: ``_job`` reads and checks the job file into a `Job`;
- problem: ``_problem.prepare`` draws and loads the training, held-out and stress sets
  (nothing compiles) into a `Problem`, which holds its job;
- method: ``_train`` (Adam through the smoothed model) or ``_cmaes`` (CMA-ES), each on
  ``_runner`` (the start, the screen, the clock) and ``_grad``'s `Evaluator`, which
  returns what it computes (values, site RMS, widths, scales);
- result: the `Result` of the method;
- report: ``_report.evaluate`` runs the held-out set on the exact model, `build_report`
  turns that into numbers, `write_report` writes each file once.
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
from ._runner import Result as Result
from ._tune import tune as tune
