"""Errors of the deployment core that name what was wrong: model files here (scene errors in `cbp_prio.scene`)."""

from __future__ import annotations


class ModelFileError(RuntimeError):
    """A models folder is missing, corrupt or does not match its manifest; the message names the file and field."""
