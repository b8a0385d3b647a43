"""The installed pendax version (`pendax.__version__`)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("pendax")
except PackageNotFoundError:  # a source tree that was not installed
    __version__ = "0.1.0+unknown"
