"""Capture agent for the single-board computer: bracketing, RAW to linear, spool and upload.

Runs without torch. Energy normalisation and the lens model come from :mod:`defocus_common`.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("defocus-rig")
except _metadata.PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "unknown"
