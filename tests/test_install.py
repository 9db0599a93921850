"""The project as a user installs it: a regular (non-editable) ``pip install .`` into a
fresh virtual environment, then the commands run from another folder on the installed
copy, with the configs it ships."""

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
TOPS = ("jaxlos", "tuning")


def _source_packages() -> set:
    return {
        ".".join(init.parent.relative_to(ROOT).parts)
        for top in TOPS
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
    assert listed == _source_packages() | {"jaxlos.configs"}, (
        "[tool.setuptools] packages in pyproject.toml must name every package folder"
    )


def _run(args, cwd, env=None, timeout=600):
    proc = subprocess.run(
        [str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip
    assert proc.returncode == 0, f"{args[:3]} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(python, jaxlos command, site-packages)`` of a venv holding a regular install.

    Fast and offline: the venv gets no pip and no dependencies of its own; a ``.pth``
    file adds this environment's site-packages after its own (a ``.pth`` there only
    extends sys.path: the editable install's finder in it is never run), and pip builds
    the wheel without build isolation and installs it without dependencies."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"  # a copy: the build's build/ and egg-info stay out of the tree
    junk = (".git", ".venv", "runs", "build", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*junk))
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=False, symlinks=os.name != "nt")  # as `python -m venv`
    scripts = env_dir / ("Scripts" if os.name == "nt" else "bin")
    python = scripts / Path(sys.executable).name
    purelib = "import sysconfig; print(sysconfig.get_path('purelib'))"
    site = Path(_run([python, "-c", purelib], tmp).strip())
    deps = dict.fromkeys([sysconfig.get_path("purelib"), sysconfig.get_path("platlib")])
    (site / "zz_test_dependencies.pth").write_text("".join(f"{d}\n" for d in deps))
    _run(
        [python, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--no-index", "--ignore-installed", src],
        tmp,
    )  # fmt: skip
    return python, scripts / "jaxlos", site


def _clean_env():
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}


@pytest.mark.slow
def test_the_install_is_the_whole_package(installed):
    _, _, site = installed
    for top in TOPS:
        assert _files(site / top, "*.py") >= _files(ROOT / top, "*.py"), top
    assert _files(site / "jaxlos" / "configs", "*.toml") == _files(ROOT / "configs", "*.toml")
    assert (site / "jaxlos" / "py.typed").is_file()
    assert not (site / "configs").exists()  # no top-level package named "configs"


@pytest.mark.slow
def test_the_installed_copy_runs_from_another_folder(installed, tmp_path):
    python, jaxlos_cmd, site = installed
    env = _clean_env()
    probe = (
        "import jaxlos, tuning\n"
        "print(jaxlos.__file__); print(tuning.__file__); print(jaxlos.shipped_configs())\n"
        "print(tuning.load_job().name)\n"  # the default job of `jaxlos tune` with no JOB
    )
    *paths, default_job = _run([python, "-c", probe], tmp_path, env).splitlines()
    for p in paths:  # the installed copy, not the source tree
        assert Path(p).is_relative_to(site) and not Path(p).is_relative_to(ROOT), p
    assert default_job

    assert "--method" in _run([jaxlos_cmd, "tune", "--help"], tmp_path, env)
    short = ["--set", "sim.horizon=0.02", "--set", "metrics.steady_start=0.01"]
    _run([jaxlos_cmd, "reproduce", "--out", "rep", *short], tmp_path, env)
    for name in ("metrics.md", "metrics.json", "fig2.png", "fig7.png"):
        assert (tmp_path / "rep" / name).is_file(), name
