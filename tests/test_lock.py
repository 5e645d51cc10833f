"""The installed package set is the locked one; a broken mujoco / mujoco-mjx pair is one line, exit 2."""

import pytest

from hvs_jax import _lock, bench, cli


def test_installed_versions_equal_the_lock():
    status = _lock.lock_status()
    assert status["lock"] is not None, "requirements.lock missing from the checkout"
    assert status["matches"], _lock.describe_lock_status(status)


def test_lock_pins_every_runtime_and_test_package():
    pins = _lock.read_lock()
    for name in (*bench.PACKAGES, "mujoco-studio", "pytest", "hypothesis", "ruff"):
        assert name in pins, name
    assert pins["jax"] == pins["jaxlib"]
    assert pins["jax"] != "0.10.2", "jax 0.10.2 miscompiles on CPU (jax-ml/jax#39103)"
    assert _lock.mjx_pair_supported(pins["mujoco"], pins["mujoco-mjx"])
    assert pins["mujoco-core"] == pins["mujoco"] == pins["mujoco-studio"]


@pytest.mark.parametrize(
    "mujoco, mjx, ok",
    [
        ("4.1.0", "4.1.0", True),
        ("4.0.1", "3.17.0", True),
        ("4.1.0", "3.17.0", False),
        ("4.0.1", "4.1.0", False),
        ("3.17.0", "3.17.0", True),
        ("4.1.0+local", "4.1.0", True),
    ],
)
def test_mjx_pair_rule(mujoco, mjx, ok):
    assert _lock.mjx_pair_supported(mujoco, mjx) is ok


def test_lock_status_names_what_differs(tmp_path):
    lock = tmp_path / "requirements.lock"
    torch = _lock.public(_lock.installed("torch") or "0")
    lock.write_text(f"# a comment\nnumpy==0.0.1\nno-such-package-hvs==1.0\ntorch=={torch}\n")
    status = _lock.lock_status(lock)
    assert not status["matches"]
    assert set(status["differ"]) == {"numpy", "no-such-package-hvs"}
    assert status["differ"]["no-such-package-hvs"] == [None, "1.0"]
    line = _lock.describe_lock_status(status)
    assert "numpy" in line and "locked 0.0.1" in line and "\n" not in line


def test_mismatched_mujoco_makes_every_command_exit_2_with_one_line(monkeypatch, capsys):
    versions = {"mujoco": "4.1.0", "mujoco-mjx": "3.17.0"}
    monkeypatch.setattr(_lock, "installed", lambda name: versions.get(name))
    for argv in (["info"], ["table1", "--out", "never_created"]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "mujoco 4.1.0" in err and "mujoco-mjx 3.17.0" in err, err
        pins = _lock.read_lock()
        assert f"mujoco=={pins['mujoco']}' 'mujoco-mjx=={pins['mujoco-mjx']}'" in err  # the lock's pair as the fix
    assert not __import__("pathlib").Path("never_created").exists()


def test_bench_skips_the_pytorch_kinematics_rows_without_torch(monkeypatch):
    import sys

    assert bench.pytorch_kinematics_missing() is None  # the [test] extra is installed here
    monkeypatch.setitem(sys.modules, "torch", None)
    note = bench.pytorch_kinematics_missing()
    assert note and "torch" in note and "ik_vs_pytorch_kinematics" in note


def test_readme_commands_and_ci_install_the_lock():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    section = readme[readme.index("## The two commands") : readme.index("## The package lock")]
    commands = re.findall(r"```bash\n(.+?)\n```", section)
    assert len(commands) == 2 and all("\n" not in c for c in commands), commands
    for c in commands:
        assert c.startswith("python3 -m venv .venv && . .venv/bin/activate && pip install -r requirements.lock ")
    assert commands[1].endswith("&& python -m pytest")
    ci_lines = [ln for ln in (root / ".ci" / "run").read_text().splitlines() if ln and not ln.startswith("#")]
    assert commands[1] in ci_lines
