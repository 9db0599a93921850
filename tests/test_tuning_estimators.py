"""The tuner's two mixes of first-order and derivative-free information: the alpha-order
estimator (`tuning._train.alpha_order`) and CMA-ES with gradient candidates injected
(`tuning._cmaes._inject_gradient`). Stand-in evaluators with a known quadratic objective
check the rules themselves; the tiny job checks that a run uses them end to end."""

from dataclasses import replace

import jax
import numpy as np
import pytest
from _tuning_job import write_job
from jaxlos.tuning._cmaes import _inject_gradient, _strategy, run_cmaes
from jaxlos.tuning._train import alpha_order, run_grad, zeroth_order

import jaxlos
from jaxlos import tuning

CENTER = np.array([0.3, -0.2, 0.5])


class Quadratic:
    """An evaluator of ``|theta - CENTER|^2`` whose first-order gradient is ``g1`` and
    whose per-variant variance is ``var1`` (what `Evaluator.values_and_grads` reports)."""

    def __init__(self, g1, var1):
        self.g1, self.var1 = np.asarray(g1, float), var1

    def population_values(self, thetas, factor):
        return np.sum((np.asarray(thetas) - CENTER) ** 2, axis=1)

    def objective_of(self, values):
        return np.asarray(values)

    def values_and_grads(self, thetas, factor):
        self.variances = np.full(len(thetas), self.var1)
        return self.population_values(thetas, factor), np.repeat(self.g1[None], len(thetas), 0)

    def value_and_grad(self, theta, factor):
        return float(self.population_values(np.asarray(theta)[None], factor)[0]), self.g1


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    return tuning.load_job(write_job(tmp_path_factory.mktemp("job") / "tiny.toml"))


def test_zeroth_order_estimates_the_gradient_of_a_quadratic(job):
    theta = np.zeros((1, 3))
    _, g0, var0 = zeroth_order(Quadratic(0, 0), job, theta, jax.random.key(0), 4000, 0.05)
    grad = 2 * (theta[0] - CENTER)
    np.testing.assert_allclose(g0[0], grad, atol=0.05)
    # each pair gives (grad . u) u exactly: its variance (trace) is (d + 1) |grad|^2
    assert var0[0] == pytest.approx(4 * np.sum(grad**2) / 4000, rel=0.15)


def test_alpha_trusts_an_unbiased_low_variance_gradient(job):
    theta = np.zeros((1, 3))
    true = 2 * (theta[0] - CENTER)
    _, g, alphas = alpha_order(Quadratic(true, 1e-8), job, theta, 0.0, jax.random.key(1), 6, 0.05)
    assert alphas[0] > 0.99
    np.testing.assert_allclose(g[0], true, atol=0.02)


def test_alpha_caps_a_biased_gradient_by_its_distance_from_zeroth_order(job):
    """A first-order gradient pointing the wrong way, however certain, gets at most
    ``gamma |g1| / (|g1 - g0| - 2 sd(g0))`` of the mix: about gamma / 1.7 here."""
    theta = np.zeros((1, 3))
    true = 2 * (theta[0] - CENTER)
    key = jax.random.key(2)
    _, g, alphas = alpha_order(Quadratic(-true, 1e-8), job, theta, 0.0, key, 200, 0.05)
    gamma = job.gradient.alpha_gamma
    assert 0.45 * gamma < alphas[0] < 0.7 * gamma
    assert np.dot(g[0], true) > 0  # the mix still points downhill


def test_alpha_order_run_reports_its_mix(job, tmp_path):
    j = replace(job, gradient=replace(job.gradient, estimator="alpha"))
    result = run_grad(j, tuning.prepare(j), tmp_path / "out", progress=False)
    alphas = [r["alpha"] for r in result.history]
    assert result.estimator == "alpha" and len(alphas) == j.optimizer.steps
    assert all(0.0 <= a <= 1.0 for a in alphas)
    assert result.exact_final <= result.exact_initial


def test_alpha_needs_forward_mode(tmp_path):
    path = write_job(tmp_path / "job.toml", gradient={"estimator": "alpha", "mode": "reverse"})
    with pytest.raises(jaxlos.ConfigError, match="gradient.estimator"):
        tuning.load_job(path)


def test_injected_candidate_lies_along_the_covariance_times_minus_gradient(job):
    es = _strategy(job, np.zeros(3))
    es.tell(es.ask(), list(np.arange(es.popsize, dtype=float)))  # a non-isotropic C
    g = np.array([1.0, -2.0, 0.5])

    class Tuned:
        project = staticmethod(lambda x: x)

    i = _inject_gradient(es, Quadratic(g, 0.0), Tuned, np.float64, 1.0)
    step = np.asarray(es.ask()[i]) - es.mean
    want = -es.sm.C @ g
    assert np.dot(step, want) / np.linalg.norm(step) / np.linalg.norm(want) > 1 - 1e-9
    assert 0.2 < es.mahalanobis_norm(step) / np.sqrt(es.N) < 3  # a sample's length


def test_cmaes_with_gradient_candidates_ranks_them(job, tmp_path, monkeypatch):
    """Every other generation has a gradient candidate, ranked in the history; pycma
    recognises each one it is told (its archive of injected candidates empties)."""
    import jaxlos.tuning._cmaes as cm

    strategies = []
    make = cm._strategy
    monkeypatch.setattr(cm, "_strategy", lambda *a: strategies.append(make(*a)) or strategies[-1])
    # float32 gains: what pycma is told differs from what it asked unless told as asked
    j = replace(job, dtype="float32", cmaes=replace(job.cmaes, gradient_every=2, generations=4))
    result = run_cmaes(j, tuning.prepare(j), tmp_path / "out", progress=False)
    assert not strategies[0]._injected_solutions_archive
    ranks = [r["gradient_rank"] for r in result.history]
    assert ranks[1] == ranks[3] == ""  # injected every other generation
    assert all(1 <= r <= j.cmaes.population for r in ranks[::2])
    assert result.exact_final <= result.exact_initial
