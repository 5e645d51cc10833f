"""The package set hvs_jax was tested with, and the mujoco / mujoco-mjx pairs it supports.

`requirements.lock` at the repository root is the exact set the README's numbers, CI and the
figures were made with (both README commands install it); `pyproject.toml` keeps ranges for
installing the package into an environment of one's own. This module reads installed versions
with `importlib.metadata` only, so it works even where importing MJX would fail.
"""

from __future__ import annotations

import re
from importlib import metadata
from pathlib import Path

LOCK_FILE = Path(__file__).resolve().parent / "requirements.lock"  # the checkout's, or the wheel's copy

# mujoco-mjx is released beside mujoco, and an MJX of one release reads fields of the MjModel of
# that release (mujoco-mjx 3.17.0 under mujoco 4.1.0 fails in mjx.put_model on `geom_solmix`).
# Supported: the same release of both, or one of these tested pairs across the 4.0 renumbering
# (mujoco 4.0.x had no mujoco-mjx 4.0.x).
TESTED_MJX_PAIRS = frozenset({("4.0.1", "3.17.0")})
_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*([^\s;#]+)")


def canonical(name: str) -> str:
    """A distribution name as PEP 503 compares it (`PyYAML` -> `pyyaml`, `a_b` -> `a-b`)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def public(version: str) -> str:
    """A version without its local label: `2.13.0+cpu` -> `2.13.0`."""
    return version.split("+", 1)[0]


def installed(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def mjx_pair_supported(mujoco_version: str, mjx_version: str) -> bool:
    """True for the same release of mujoco and mujoco-mjx, or a tested pair."""
    m, x = public(mujoco_version), public(mjx_version)
    return m == x or (m, x) in TESTED_MJX_PAIRS


def check_mjx_pair() -> str | None:
    """None if the installed mujoco and mujoco-mjx work together, else a one-line message."""
    m, x = installed("mujoco"), installed("mujoco-mjx")
    if m is None or x is None:
        missing = " and ".join(n for n, v in (("mujoco", m), ("mujoco-mjx", x)) if v is None)
        return f"{missing} not installed: pip install -r requirements.lock (README, 'The two commands')"
    if mjx_pair_supported(m, x):
        return None
    try:
        pins = read_lock()
        fix = f"pip install 'mujoco=={pins['mujoco']}' 'mujoco-mjx=={pins['mujoco-mjx']}' (the lock's pair)"
    except (OSError, KeyError):
        fix = "install the same release of both"
    return f"mujoco {m} and mujoco-mjx {x} are not a supported pair (MJX must match its mujoco release): {fix}"


def read_lock(path: Path = LOCK_FILE) -> dict[str, str]:
    """The lock's pins, canonical name -> version."""
    pins = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        m = _REQ.match(line)
        if m:
            pins[canonical(m.group(1))] = m.group(2)
    return pins


def lock_status(path: Path = LOCK_FILE) -> dict:
    """Installed against locked: {"lock": path | None, "matches": bool, "differ": {name: [installed, locked]}}.

    Local version labels are ignored (the lock's `torch==2.13.0` is the `2.13.0+cpu` build).
    Without a lock file (a wheel install, not a checkout), "lock" is None and "matches" False.
    """
    if not path.is_file():
        return {"lock": None, "matches": False, "differ": {}}
    differ = {}
    for name, locked in sorted(read_lock(path).items()):
        have = installed(name)
        if have is None or public(have) != public(locked):
            differ[name] = [have, locked]
    return {"lock": str(path), "matches": not differ, "differ": differ}


def describe_lock_status(status: dict) -> str:
    """One line for `hvs info`."""
    if status["lock"] is None:
        return "no requirements.lock beside the package (not a checkout): versions not compared"
    if status["matches"]:
        return f"installed = locked ({status['lock']})"
    parts = [f"{n} {have or 'missing'} (locked {want})" for n, (have, want) in status["differ"].items()]
    return "differs from the lock: " + ", ".join(parts)
