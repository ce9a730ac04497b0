"""Capture agent for the single-board computer: bracketing, RAW to linear, spool and upload.

Runs without torch. Energy normalisation and the lens model come from :mod:`defocus_common`.
"""
