"""The package's version, in a module of its own.

Modules that need the version (e.g. :mod:`sb3_gps.algos.base`, which puts it in the plan cache's keys) import
it from here, not from :mod:`sb3_gps`: the package's ``__init__`` imports :mod:`sb3_gps.algos`, so reading
``sb3_gps.__version__`` there would be an import cycle through the partially initialised package.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sb3-gps")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

__all__ = ["__version__"]
