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
