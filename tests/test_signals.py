"""Ctrl-C and SIGTERM at any moment of an `hvs` command: one line on stderr, exit 130 / 143, no
segfault, and the store as a SIGKILL leaves it (whole chunks only; a rerun resumes).

Before, a SIGINT during the loop's compile was lost (the sweep ran on to exit 0) or, raised
after it, ended in a segfault (exit 139). No loop is compiled here: the sweep runs with the
fake batch of tests/_fake_batch.py, whose second chunk compiles a program of its own.
"""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hvs_jax import cli, loop, sweep

FAKE = Path(__file__).with_name("_fake_batch.py")
sys.path.insert(0, str(FAKE.parent))
from _fake_batch import fake_run_batch  # noqa: E402

ROOT = FAKE.parents[1]


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    env.pop("XLA_FLAGS", None)
    return env


def _errors(stderr: str) -> list[str]:
    """stderr without the progress bar and the fake's own note."""
    return [x for x in stderr.splitlines() if not x.startswith(("[", "fake:"))]


def test_a_signal_at_start_up_is_one_line():
    """While jax and MJX are imported (the first seconds of every command)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "hvs_jax.cli", "info"], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130 and _errors(err.decode()) == [
        "hvs: interrupted (SIGINT): stopped; whole files and stored chunks are kept"
    ], err.decode()[-2000:]


@pytest.mark.parametrize(
    "sig, status, name", [(signal.SIGINT, 130, "interrupted (SIGINT)"), (signal.SIGTERM, 143, "terminated (SIGTERM)")]
)
def test_a_signal_during_a_compile_keeps_the_store(sweep_spec_path, tmp_path, capsys, monkeypatch, sig, status, name):
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        str(FAKE),
        "sweep",
        str(sweep_spec_path),
        "--out",
        str(out),
        "--quiet",
    ]  # the signal's line only
    p = subprocess.Popen(cmd, env=_env(FAKE_SLOW_COMPILE="1"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = []
    for line in p.stderr:  # chunk 0 stored, chunk 1 compiling
        seen.append(line.decode())
        if line.startswith(b"fake: compiling"):
            break
    time.sleep(0.5)
    p.send_signal(sig)
    rest = p.stderr.read().decode()
    p.wait(timeout=60)
    err = _errors("".join(seen) + rest)
    assert p.returncode == status and err == [f"hvs: {name}: stopped; whole files and stored chunks are kept"], (
        p.returncode,
        err,
    )
    with sqlite3.connect(out / sweep.STORE) as con:
        assert con.execute("SELECT count(*) FROM chunks").fetchone()[0] == 1
    monkeypatch.setattr(loop, "run_batch", fake_run_batch)  # the rerun resumes: chunks 1 and 2
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(out)]) == 0
    capsys.readouterr()
    with sqlite3.connect(out / sweep.STORE) as con:
        assert con.execute("SELECT count(*) FROM rows").fetchone()[0] == 48
