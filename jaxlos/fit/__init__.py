"""``jaxlos fit``: calibration of config values from measured logs (docs/logs.md).

`read_log` / `write_log` handle the log format; `prepare` checks a log, a config and the
fitted keys before anything compiles; `run` fits them (`FitResult`); `write` writes the
report, the fitted config and a tuning job on it.
"""

from ._log import Log as Log
from ._log import read_log as read_log
from ._log import write_log as write_log
from ._params import parse_param as parse_param
from ._report import summary as summary
from ._report import write as write
from ._run import FitResult as FitResult
from ._run import prepare as prepare
from ._run import run as run
