"""The project as a user installs it: a regular ``pip install .`` and an editable
``pip install -e .``, each into a fresh virtual environment; the commands run from another
folder on the installed copy, with the configs it ships, and the test suite is found
whichever way it is started (``python -m pytest`` or ``pytest``, from the root or from
``tests/``). CI runs the README's install and test command as written; these tests keep
the other ways from breaking unnoticed."""

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent  # the source tree: what gets installed
# Source folder -> the package it installs as (pyproject.toml's package-dir mapping).
TOPS = {"jaxlos": "jaxlos", "tuning": "jaxlos.tuning", "configs": "jaxlos.configs"}


def _source_packages() -> set:
    return {
        ".".join((package, *init.parent.relative_to(ROOT / top).parts))
        for top, package in TOPS.items()
        for init in (ROOT / top).rglob("__init__.py")
    }


def _files(folder: Path, pattern: str) -> set:
    return {
        p.relative_to(folder).as_posix()
        for p in folder.rglob(pattern)
        if "__pycache__" not in p.parts
    }


def test_pyproject_lists_every_package():
    """pyproject.toml lists the packages (it maps configs/ to jaxlos.configs, which
    discovery cannot), so a new package folder has to be added there to be installed."""
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(pyproject["tool"]["setuptools"]["packages"])
    assert listed == _source_packages(), (
        "[tool.setuptools] packages in pyproject.toml must name every package folder"
    )


def _run(args, cwd, env=None, timeout=600):
    proc = subprocess.run(
        [str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip
    assert proc.returncode == 0, f"{args[:3]} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def _dependencies(tmp: Path) -> Path:
    """A folder of links to this environment's packages, jaxlos itself left out (an
    installed or editable jaxlos here must not shadow the one under test). Named
    site-packages, as such a folder is: hypothesis' pytest plugin takes modules outside
    one for the user's own and parses every one of them at collection (14 s)."""
    deps = tmp / "deps" / "site-packages"
    deps.mkdir(parents=True)
    for folder in dict.fromkeys([sysconfig.get_path("purelib"), sysconfig.get_path("platlib")]):
        for item in Path(folder).iterdir():
            skip = item.name.startswith(("jaxlos", "__editable__")) or item.suffix == ".pth"
            if not skip and not (deps / item.name).exists():
                (deps / item.name).symlink_to(item)
    return deps


@pytest.fixture(scope="module", params=["regular", "editable"])
def installed(request, tmp_path_factory):
    """``(python, jaxlos command, site-packages, source)`` of a venv holding a regular
    (``pip install .``) or editable (``pip install -e .``) install of a copy of the tree.

    Fast and offline: the venv gets no pip and no dependencies of its own; a ``.pth``
    file adds this environment's packages after its own, and pip builds without build
    isolation and installs without dependencies."""
    tmp = tmp_path_factory.mktemp(request.param)
    src = tmp / "src"  # a copy: the build's build/ and egg-info stay out of the tree
    junk = (".git", ".venv", "runs", "build", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*junk))
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=False, symlinks=os.name != "nt")  # as `python -m venv`
    scripts = env_dir / ("Scripts" if os.name == "nt" else "bin")
    python = scripts / Path(sys.executable).name
    purelib = "import sysconfig; print(sysconfig.get_path('purelib'))"
    site = Path(_run([python, "-c", purelib], tmp).strip())
    (site / "zz_test_dependencies.pth").write_text(f"{_dependencies(tmp)}\n")
    editable = ["-e"] if request.param == "editable" else []
    _run(
        [python, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--no-index", "--ignore-installed", *editable, src],
        tmp,
    )  # fmt: skip
    # the `pytest` command as pip writes console scripts: no checkout on sys.path
    (scripts / "pytest").write_text(
        f"#!{python}\nimport sys\nfrom pytest import console_main\nsys.exit(console_main())\n"
    )
    (scripts / "pytest").chmod(0o755)
    return python, scripts / "jaxlos", site, src, request.param


def _clean_env():
    """The environment a user has: not the suite's PYTHONSAFEPATH, so that `python -m
    pytest` at the root puts the checkout first on sys.path as it does for a user."""
    drop = ("PYTHONPATH", "PYTHONHOME", "PYTHONSAFEPATH")
    return {k: v for k, v in os.environ.items() if k not in drop}


def test_the_suite_imports_the_installed_jaxlos():
    """Whichever way pytest was started, the suite sees the whole installed package:
    the configs and the tuner the wheel maps in, not a checkout's partial jaxlos."""
    import jaxlos
    from jaxlos import tuning

    assert (jaxlos.shipped_configs() / "case1.toml").is_file()
    assert tuning.load_job().name
    assert "tuning" not in sys.modules  # no top-level package named "tuning"


@pytest.mark.slow
def test_the_install_is_the_whole_package(installed):
    _, _, site, src, mode = installed
    if mode == "editable":
        return  # nothing is copied: the checkout is the package
    for top, package in TOPS.items():
        pattern = "*.toml" if top == "configs" else "*.py"
        assert _files(site.joinpath(*package.split(".")), pattern) >= _files(ROOT / top, pattern)
    assert (site / "jaxlos" / "py.typed").is_file()
    for name in ("configs", "tuning"):  # generic names any other package may claim
        assert not (site / name).exists(), name


@pytest.mark.slow
def test_the_installed_copy_runs_from_another_folder(installed, tmp_path):
    python, jaxlos_cmd, site, src, mode = installed
    env = _clean_env()
    probe = (
        "import jaxlos\nfrom jaxlos import tuning\n"
        "print(jaxlos.__file__); print(tuning.__file__); print(jaxlos.shipped_configs())\n"
        "print(tuning.load_job().name)\n"  # the default job of `jaxlos tune` with no JOB
    )
    *paths, default_job = _run([python, "-c", probe], tmp_path, env).splitlines()
    home = site if mode == "regular" else src
    for p in paths:  # the installed copy, not the source tree this test runs from
        assert Path(p).is_relative_to(home) and not Path(p).is_relative_to(ROOT), p
    assert default_job

    assert "--method" in _run([jaxlos_cmd, "tune", "--help"], tmp_path, env)
    if mode == "regular":  # one short run of a whole command on a shipped config is enough
        short = ["--set", "sim.horizon=0.02", "--set", "metrics.steady_start=0.01"]
        _run([jaxlos_cmd, "simulate", "case1.toml", "--out", "sim", *short], tmp_path, env)
        for name in ("metrics.md", "metrics.json", "traces.npz", "rate_pitch.png"):
            assert (tmp_path / "sim" / name).is_file(), name


@pytest.mark.slow
@pytest.mark.parametrize("where", ["root", "tests"])
@pytest.mark.parametrize("start", ["python -m pytest", "pytest"])
def test_the_suite_starts_every_common_way(installed, where, start):
    """`python -m pytest` at the root puts the checkout first on sys.path; the suite must
    still collect every test module and test the installed copy."""
    python, _, _, src, _ = installed
    runner = [python, "-m", "pytest"] if start == "python -m pytest" else [python.parent / "pytest"]
    cwd = src if where == "root" else src / "tests"
    # every test module is imported (collected); the one check above is run, in this
    # process (`-n 0`: workers would each collect the suite again)
    args = ["-q", "-n", "0", "-p", "no:cacheprovider",
            "-k", "test_the_suite_imports_the_installed_jaxlos"]  # fmt: skip
    out = _run([*runner, *args], cwd, _clean_env())
    assert out.strip().splitlines()[-1].startswith("1 passed"), out[-2000:]
