"""Result files written whole or not at all: a temporary file in the same folder, then a rename."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def atomic_write_text(path: Path, text: str, halfway: Callable[[], None] | None = None) -> None:
    """Write `text` to `path` so that a reader (or a crash) sees the old file or the new, never a part.

    `halfway` (tests): called with half of the text written to the temporary file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", newline="") as f:
            if halfway is not None:
                f.write(text[: len(text) // 2])
                f.flush()
                halfway()
                f.write(text[len(text) // 2 :])
            else:
                f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
