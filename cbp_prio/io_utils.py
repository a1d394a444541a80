"""Atomic file writes (temp file in the same folder + rename), used by every command that writes."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write bytes so that readers see the old file or the whole new one, never a part.

    Args:
        path: destination (parent folders are created).
        data: content.

    Returns:
        The path written.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".tmp-", suffix=out.suffix)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def write_json_atomic(path: str | os.PathLike[str], obj: Any, indent: int = 2) -> Path:
    """Write JSON atomically (see `write_bytes_atomic`).

    Args:
        path: destination.
        obj: JSON-serialisable object.
        indent: indentation.

    Returns:
        The path written.
    """
    return write_bytes_atomic(path, (json.dumps(obj, indent=indent) + "\n").encode())
