"""Where the harness keeps what it computes once per machine: compiled kernels, design tables.

``$XDG_CACHE_HOME/fivebar-hil/<kind>`` (default ``~/.cache``), else the system's temporary directory when that
is not writable.  What is kept there is keyed by what it depends on; deleting it only costs the time to make it
again.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_dir(kind: str) -> Path | None:
    """The writable cache directory for ``kind`` (created), or None when there is none."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    for d in (Path(base) / "fivebar-hil" / kind, Path(tempfile.gettempdir()) / f"fivebar-hil-{kind}"):
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    return None
