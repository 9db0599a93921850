"""Where the shipped configs are, in a clone and in an installed copy alike."""

from importlib.resources import files
from pathlib import Path


def shipped_configs() -> Path:
    """The folder of the configs that ship with jaxlos (``case2.toml``, the sweep specs,
    ``tune_default.toml``, ...): the source tree's ``configs/`` under an editable install,
    the package data of ``jaxlos.configs`` under a regular one.

    Example: ``jaxlos.load_config(jaxlos.shipped_configs() / "case2.toml")``.
    """
    folder = files("jaxlos.configs")
    if not isinstance(folder, Path):  # e.g. imported from a zip: configs are read as files
        raise RuntimeError(f"jaxlos' configs are not a folder on disk ({folder!r})")
    return folder


def find_config(path) -> Path:
    """``path`` if it exists, else the shipped config of that file name if there is one
    (so ``jaxlos sweep sweep_load.toml`` works from any folder), else ``path`` (whose
    reader then reports it missing)."""
    path = Path(path)
    if not path.exists() and (shipped_configs() / path.name).is_file():
        return shipped_configs() / path.name
    return path
