"""Fuzzed inputs: the shipped configs, sweep specs and tuning jobs, mutated
(wrong types, signs, NaN/inf, huge and tiny values, unknown keys, missing sections),
either load or raise `jaxlos.ConfigError`, never another exception. Seeded
(``derandomize``), so a failure is the same case on every run; loading only, nothing
compiles."""

import copy
import math
import warnings

import pytest
from _tuning_job import JOB

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import jaxlos  # noqa: E402
from jaxlos._sizes import check_sweep  # noqa: E402
from jaxlos.sweep import build_variants  # noqa: E402
from jaxlos.sweep._run import float_dtype  # noqa: E402
from jaxlos.sweep._spec import spec_from_dict  # noqa: E402

CONFIGS = jaxlos.shipped_configs()
SCENARIOS = {p.name: jaxlos.read_toml(p) for p in sorted(CONFIGS.glob("*.toml"))
             if not p.name.startswith(("sweep_", "tune_"))}  # fmt: skip
SWEEPS = {p.name: jaxlos.read_toml(p) for p in sorted(CONFIGS.glob("sweep_*.toml"))}
JOBS = {p.name: jaxlos.read_toml(p) for p in sorted(CONFIGS.glob("tune_*.toml"))}
JOBS["tiny"] = JOB  # small enough to prepare (draw and load both sets) in each case


def fuzz(cases: int):
    """Seeded settings: the same ``cases`` cases on every run, no example database."""
    return settings(
        max_examples=cases, derandomize=True, deadline=None, database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )  # fmt: skip


def nested(depth: int, leaf=1.0):
    """A value ``depth`` tables and lists deep (the loaders refuse past 64)."""
    value = leaf
    for i in range(depth):
        value = {"a": value} if i % 2 else [value]
    return value


DEEP = st.builds(nested, st.sampled_from([2, 63, 64, 65, 500, 5000]))


# What a value may be replaced by: every TOML type and the numbers that break code.
ODD_NUMBERS = [0, -1, 1, -0.0, 2**31, 2**63 - 1, -(2**63), 10**30, math.nan, math.inf,
               -math.inf, 1e308, -1e308, 1e-308, 5e-324, 1e-12, 1e12, 0.5, 3.7]  # fmt: skip
VALUES = st.one_of(
    st.sampled_from(ODD_NUMBERS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.booleans(),
    st.sampled_from(["", "foo", "1.0", "nan", "linear", "log", "pid", "pitch", "float64"]),
    st.lists(st.sampled_from([0, 1.0, -2.5, math.nan, "x", True]), max_size=4),
    st.builds(dict),
    st.dictionaries(st.sampled_from(["x", "const", "amp", "key", "low"]),
                    st.sampled_from([1.0, -1.0, "a", math.inf]), max_size=2),
    st.none(),  # not TOML, but the loaders also take dicts from Python
    DEEP,
)  # fmt: skip
SCALES = st.sampled_from([-1.0, 0.0, 1e-300, 1e-9, 1e9, 1e300, math.inf, math.nan])
# Around the Nyquist frequencies of the shipped loops (rate 5 kHz, current 10 kHz) and far
# past them; 20000.5 Hz would alias to 0.5 Hz at 20 kHz.
FREQUENCIES = st.sampled_from([0.0, 0.5, 4999.0, 5000.0, 5000.5, 9999.9, 1e4, 10000.5,
                               20000.5, 1e9, 1e300])  # fmt: skip
FREQUENCY_KEYS = ("freq_hz", "f0_hz", "f1_hz")




def _paths(node, prefix=()):
    """Every (path to a table or list entry) in a parsed TOML document, to 16 levels (a
    value nested deeper by an earlier mutation is not walked into)."""
    out = []
    if len(prefix) > 16:
        return out
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in items:
        out.append((*prefix, k))
        if isinstance(v, (dict, list)):
            out.extend(_paths(v, (*prefix, k)))
    return out


@st.composite
def mutated(draw, documents: dict):
    """A shipped document with one to three mutations."""
    name = draw(st.sampled_from(sorted(documents)))
    doc = copy.deepcopy(documents[name])
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        *head, last = path
        parent = doc
        for k in head:
            parent = parent[k]
        old = parent[last]
        op = draw(st.sampled_from(["replace", "scale", "delete", "unknown", "stringify",
                                   "frequency"]))  # fmt: skip
        freqs = [p for p in paths if p[-1] in FREQUENCY_KEYS]
        if op == "frequency" and freqs:  # a signal's frequency near or past a Nyquist
            *head, last = draw(st.sampled_from(freqs))
            parent = doc
            for k in head:
                parent = parent[k]
            parent[last] = draw(FREQUENCIES)
        elif op == "replace":
            parent[last] = draw(VALUES)
        elif op == "scale" and isinstance(old, (int, float)) and not isinstance(old, bool):
            parent[last] = old * draw(SCALES)
        elif op == "delete" and isinstance(parent, dict):
            del parent[last]
        elif op == "unknown" and isinstance(old, dict):
            old[draw(st.sampled_from(["bogus", "x.y", "", "gains", "sim"]))] = draw(VALUES)
        elif op == "stringify" and not isinstance(old, (dict, list)):
            parent[last] = str(old)
        else:
            parent[last] = draw(VALUES)
    return name, doc


def _loads_or_config_error(load, *args):
    """``load(*args)`` loads or raises `ConfigError`; a numpy warning (an invalid cast,
    an overflow) is an error too: it means a bad value got past the checks."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            load(*args)
        except jaxlos.ConfigError:
            pass


@fuzz(300)
@given(mutated(SCENARIOS))
def test_fuzzed_configs_load_or_raise_config_error(case):
    name, table = case
    _loads_or_config_error(jaxlos.params_from_dict, table, name)


def _sweep(table):
    spec = spec_from_dict(table, source="fuzz.toml", base_dir=CONFIGS)
    dtype = float_dtype(spec.dtype, spec.source)
    check_sweep(spec, build_variants(spec), dtype)


@fuzz(200)
@given(mutated(SWEEPS))
def test_fuzzed_sweep_specs_load_or_raise_config_error(case):
    _loads_or_config_error(_sweep, case[1])


def _job(name, table):
    from jaxlos.tuning import parse_job, prepare
    from jaxlos.tuning._tune import check_tune

    job = parse_job(table, CONFIGS / (name if name != "tiny" else "tiny.toml"))
    if name == "tiny":
        check_tune(job)
        prepare(job)


@fuzz(200)
@given(mutated(JOBS))
def test_fuzzed_tuning_jobs_load_or_raise_config_error(case):
    _loads_or_config_error(_job, *case)


@fuzz(200)
@given(
    st.one_of(
        st.tuples(st.sampled_from([0.0, -1.0, 1e-3, 0.1, 1.0, math.inf, math.nan]),
                  st.sampled_from([1.0, 100.0, 1e4, 1e300, math.inf]),
                  st.one_of(st.integers(-2, 50), st.sampled_from(
                      [1e8 + 1, 1e12, 2.0**63, 1e300, 2.5, math.nan, math.inf])))
        .map(lambda t: ":".join(map(str, t))),
        st.lists(st.sampled_from(["1", "0", "-2", "nan", "1e300", "x", ""]), max_size=5)
        .map(",".join),
    )
)  # fmt: skip
def test_fuzzed_frequency_grids_parse_or_raise_config_error(text):
    """``--freqs`` (LO:HI:N or a list): a small grid or a ConfigError, never an attempt to
    allocate a grid past the size limit."""
    from jaxlos.freqresp._run import parse_freqs

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an inf or NaN got into the grid
        try:
            freqs = parse_freqs(text)
        except jaxlos.ConfigError:
            return
    assert 1 <= len(freqs) <= 50 and all(f > 0 for f in freqs)


# -- what the fuzzer found, each refused by its loader now -------------------------------


def _with(doc, path, value):
    doc = copy.deepcopy(doc)
    *head, last = path
    parent = doc
    for k in head:
        parent = parent[k]
    parent[last] = value
    return doc


@pytest.mark.parametrize("text", ["0.0:1.0:inf", "1:inf:3", "1:nan:3"])
def test_found_frequency_grids(text):
    """OverflowError (int of inf), inf frequencies from geomspace."""
    from jaxlos.freqresp._run import parse_freqs

    with pytest.raises(jaxlos.ConfigError, match="--freqs"):
        parse_freqs(text)


@pytest.mark.parametrize(
    "path, value, key",
    [(("sim", "horizon"), 2e305, "sim.horizon"),  # OverflowError: inf steps
     (("sim", "seed"), 2.0**64, "sim.seed"),  # wrapped in the int64 cast
     (("sim", "seed"), 2**63, "sim.seed")],
)  # fmt: skip
def test_found_config_values(path, value, key):
    with pytest.raises(jaxlos.ConfigError, match=key):
        jaxlos.params_from_dict(_with(SCENARIOS["case2.toml"], path, value), "case2.toml")


@pytest.mark.parametrize(
    "path, value, key",
    [(("controllers",), [{}, "pid"], "controllers"),  # TypeError: unhashable
     (("monte_carlo",), {"samples": 2, "draw": [{"key": "plant.inertia_scale",
      "dist": ["uniform"], "low": 0.5, "high": 1.0}]}, "dist")],
)  # fmt: skip
def test_found_sweep_values(path, value, key):
    with pytest.raises(jaxlos.ConfigError, match=key):
        _sweep(_with(SWEEPS["sweep_load.toml"], path, value))


@pytest.mark.parametrize(
    "path, value, key",
    [(("tune", "compare"), [["pid"]], "tune.compare"),  # TypeError: unhashable
     (("scenario", 0, "train", "plant.inertia_scale"),
      {"dist": [1], "low": 0.5, "high": 1.0}, "dist")],
)  # fmt: skip
def test_found_job_values(path, value, key):
    with pytest.raises(jaxlos.ConfigError, match=key):
        _job("tiny", _with(JOB, path, value))
