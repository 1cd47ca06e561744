"""The built-in templates, one folder per target (c/, python/): the package `toolchain.templates`.

pyproject.toml maps this folder into the package, so the editable install and a wheel both find
the templates through importlib.resources; this folder stays their one source.
"""
