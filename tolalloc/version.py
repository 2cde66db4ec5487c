"""The installed tolalloc version (from the package metadata)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tolalloc")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
