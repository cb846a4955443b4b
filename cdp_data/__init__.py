"""cdp_data — episode recording, segmentation, training shards and reports."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("contactdp")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0+unknown"
