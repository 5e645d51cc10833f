"""The configs and sweeps the package ships, by name from any folder; `hvs keys`; and a built
wheel, installed outside the checkout, that finds its configs, sweeps and lock. No loop is
compiled."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from hvs_jax import cli, sweep, tune
from hvs_jax import config as config_lib
from hvs_jax.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_a_shipped_config_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert config_lib.load("ball") == config_lib.load(ROOT / "configs" / "ball.toml")
    assert config_lib.load("hand.toml") == config_lib.load(ROOT / "configs" / "hand.toml")
    assert config_lib.shipped_names("config") == sorted(p.stem for p in (ROOT / "configs").glob("*.toml"))


def test_a_path_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("ball").write_text("[goal]\nalpha = 0.5\n")
    assert config_lib.load("ball").goal.alpha == 0.5


def test_shipped_sweeps_and_tune_files_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = sweep.load_spec("alpha_hysteresis")
    assert s == sweep.load_spec(ROOT / "sweeps" / "alpha_hysteresis.toml")
    t = tune.load_spec("tune_velocity")  # its config is "../configs/velocity.toml", beside the sweeps
    assert t.base == config_lib.load(ROOT / "configs" / "velocity.toml")
    assert "tune_velocity" not in config_lib.shipped_names("sweep") and "weights" in config_lib.shipped_names("sweep")


def test_an_unknown_name_lists_the_shipped_ones(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"config file not found: bal \(shipped: ball, bullseye, .*or give a path\)"):
        config_lib.load("bal")
    assert cli.main(["run", "bal", "--out", "x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "shipped: ball" in err and not Path("x").exists()


def test_hvs_keys_lists_every_key_with_its_declaration(capsys):
    assert cli.main(["keys", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["key"] for r in rows] == list(config_lib.keys())
    alpha = next(r for r in rows if r["key"] == "goal.alpha")
    meta = config_lib.field_meta("goal.alpha")
    assert alpha == {
        "key": "goal.alpha",
        "default": 0.8,
        "unit": meta["unit"],
        "range": f"[{meta['lo']}, {meta['hi']}]",
        "role": "tunable",
        "source": meta["source"],
    }
    mode = next(r for r in rows if r["key"] == "master.mode")
    assert mode["range"] == " | ".join(config_lib.field_meta("master.mode")["choices"])


def test_hvs_keys_filters_by_prefix_or_glob(capsys):
    assert cli.main(["keys", "goal."]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == [k for k in config_lib.keys() if k.startswith("goal.")]
    assert cli.main(["keys", "*hysteresis_m"]) == 0
    assert [line.split()[0] for line in capsys.readouterr().out.splitlines()] == ["master.hysteresis_m"]
    assert cli.main(["keys", "no_such_key"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_a_built_wheel_ships_configs_sweeps_and_lock(tmp_path):
    """The wheel, unpacked outside the checkout and imported from there (no checkout on the path),
    runs `hvs keys goal.`, loads the ball's config and the alpha sweep by name, and finds its lock."""
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q", "-w", str(dist)],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    (wheel,) = dist.glob("hvs_jax-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        z.extractall(site)
    for name in ("hvs_jax/configs/ball.toml", "hvs_jax/sweeps/alpha_hysteresis.toml", "hvs_jax/requirements.lock"):
        assert name in names
    check = (
        "import hvs_jax, sys; from pathlib import Path\n"
        f"assert Path(hvs_jax.__file__).is_relative_to({str(site)!r}), hvs_jax.__file__\n"
        "from hvs_jax import cli, config, sweep, _lock\n"
        "assert config.load('ball').experiment.name == 'ball'\n"
        "assert sweep.load_spec('alpha_hysteresis').experiments\n"
        "assert _lock.lock_status()['lock'] is not None\n"
        "sys.exit(cli.main(['keys', 'goal.']))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run(
        [sys.executable, "-c", check],
        cwd=tmp_path,
        env={**env, "PYTHONPATH": str(site)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith("goal.alpha")
