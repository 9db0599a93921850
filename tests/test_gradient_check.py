"""The gradient check tells a chaotic smoothing (one width of 1e-3 at every sign site,
where the super-twisting current loop's error of about 0.5 A sees an almost-discontinuous
sign) from an informative one (each site's width its own steady RMS): a 1e-12 step moves
the smoothed loss linearly only in the second, and only there does the gradient point
where the exact model improves."""

import jax
import pytest
from _tuning_job import write_job
from jaxlos.tuning import _check
from jaxlos.tuning._train import initial_scores

from jaxlos import SITES, tuning

SETTING = dict(
    gains={"k1": {"lower": 2.0, "upper": 2000.0}, "L": {"lower": 0.5, "upper": 2000.0}},
    train={"variants": 2, "horizon": 0.3, "steady_start": 0.1},
    heldout={"variants": 2, "horizon": 0.3, "steady_start": 0.1},
    gradient={"window": 0},
)


def _check_at_initial(tmp_path, widths):
    job = tuning.load_job(write_job(tmp_path / "job.toml", **SETTING,
                                    smoothing={"factor": 1.0, "widths": widths}))  # fmt: skip
    problem = tuning.prepare(job)
    ev = problem.evaluator()
    theta = problem.tuned.init_theta()
    initial_scores(ev, theta)
    return _check.check_gradient(ev, theta, 1.0, "initial", ev64=_check.float64_twin(problem, ev))


@pytest.mark.slow
@pytest.mark.skipif(not jax.config.jax_enable_x64, reason="the chaos test runs in float64")
def test_check_tells_chaotic_from_informative(tmp_path):
    chaotic = _check_at_initial(tmp_path, {k: 1e-3 for k in SITES})
    informative = _check_at_initial(tmp_path, "rms")
    assert informative.linear and informative.informative, _check.describe(informative)
    assert min(informative.cosine.values()) > 0.5
    assert chaotic.linear is False and not chaotic.informative, _check.describe(chaotic)
