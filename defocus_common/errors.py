"""The project's base error for input that breaks a rule (a file, an option, a name, a value a user gave).

Every error the project raises about its input derives from :class:`InputError` (scene, RAW, rig, calibration,
id and wire errors included), and the command lines turn exactly these — with OSError for files and disks
and the device and service errors — into one line. A plain ValueError is a bug and keeps its traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Input broke a rule; the message names the field or file and the bound."""
