"""The configs that ship with jaxlos: scenarios, sweep specs and tuning jobs (TOML).

Installed as the package ``jaxlos.configs`` (pyproject.toml maps it to this folder), so
a wheel carries them; `jaxlos.shipped_configs` gives their folder.
"""
