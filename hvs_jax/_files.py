"""Output files: the code that wrote them, and files written whole or not at all.

- `code_identity`: the code a result came from: a hash of the package's source files, and the
  git commit and dirty flag when the package runs from a checkout. A sweep store keeps the
  hash in its fingerprint (a resume under other code is refused); every summary.json carries
  the whole identity (`write_summary`).
- `atomic_write_text`: a temporary file in the same folder, then a rename.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess
from collections.abc import Callable
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parent


def source_digest(root: Path = PACKAGE_ROOT) -> str:
    """sha256 over the package's files (names and contents; __pycache__ left out)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if "__pycache__" in rel.parts or p.suffix in (".pyc", ".pyo") or not p.is_file():
            continue
        h.update(rel.as_posix().encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def _git(root: Path, *args: str) -> str | None:
    try:
        r = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=10,
            env={**os.environ, "GIT_OPTIONAL_LOCKS": "0"},  # a status that never writes the index
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


@functools.cache
def code_identity() -> dict:
    """{"version", "source_sha256"} and, in a git checkout, "commit" and "dirty" (uncommitted
    changes under the package's folder)."""
    import hvs_jax

    ident = {"version": hvs_jax.__version__, "source_sha256": source_digest()}
    checkout = PACKAGE_ROOT.parent
    if (checkout / ".git").exists():
        commit = _git(checkout, "rev-parse", "HEAD")
        status = _git(checkout, "status", "--porcelain", "--", PACKAGE_ROOT.name)
        if commit:
            ident["commit"] = commit
            ident["dirty"] = bool(status) if status is not None else None
    return ident


def describe_code(ident: dict) -> str:
    """'source 1a2b3c4d5e6f, commit e7c9b8b12142 (dirty)' for a one-line message."""
    text = f"source {str(ident.get('source_sha256'))[:12]}"
    if ident.get("commit"):
        text += f", commit {ident['commit'][:12]}" + (" (dirty)" if ident.get("dirty") else "")
    return text


def write_summary(path: Path, summary: dict) -> None:
    """summary.json: `summary` with the code identity added, written whole."""
    atomic_write_text(path, json.dumps({**summary, "code": code_identity()}, indent=2) + "\n")


# ------------------------------------------------------------------------- whole files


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
