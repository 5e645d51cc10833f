"""The XLA:CPU setting and the compilation cache are in force at every entry point."""

import os
import subprocess
import sys

from hvs_jax import _env

FLAGS_OF = "import hvs_jax, os, jax; jax.devices(); print(os.environ['XLA_FLAGS'])"


def _run(code, **env):
    full = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    full.update(env)
    return subprocess.run([sys.executable, "-c", code], env=full, capture_output=True, text=True, check=True)


def test_set_xla_flags_adds_each_missing_flag():
    env = {}
    added = _env.set_xla_flags(env)
    assert "--xla_cpu_use_fusion_emitters=false" in env["XLA_FLAGS"]
    assert len(added) == len(_env.default_flags())
    assert _env.set_xla_flags(env) == []  # idempotent


def test_user_setting_is_kept():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    _env.set_xla_flags(env)
    assert "--xla_cpu_use_fusion_emitters=true" in env["XLA_FLAGS"]
    assert "--xla_cpu_use_fusion_emitters=false" not in env["XLA_FLAGS"]


def test_import_sets_flags_before_backend_starts():
    out = _run(FLAGS_OF).stdout
    assert "--xla_cpu_use_fusion_emitters=false" in out


def test_this_test_process_runs_with_the_flag():
    assert "--xla_cpu_use_fusion_emitters" in os.environ["XLA_FLAGS"]


def test_late_import_warns():
    code = "import jax; jax.devices(); import warnings; warnings.simplefilter('always'); import hvs_jax"
    res = _run(code)
    assert "100-500x slower" in res.stderr


def test_compilation_cache_is_on(tmp_path):
    """The cache is in the user cache folder and keeps even an op-by-op compile of a few ms
    (_env.CACHE_MIN_COMPILE_S), so the next process loads it instead of compiling."""
    code = (
        "import hvs_jax, jax, jax.numpy as jnp; print(jax.config.jax_compilation_cache_dir); "
        "print(jax.config.jax_persistent_cache_min_compile_time_secs); jnp.sin(jnp.arange(7.0)).block_until_ready()"
    )
    folder, floor = _run(code, XDG_CACHE_HOME=str(tmp_path)).stdout.split()
    assert folder == str(tmp_path / "hvs_jax" / "jax") and float(floor) == _env.CACHE_MIN_COMPILE_S
    assert any(p.name.startswith("jit_sin-") for p in (tmp_path / "hvs_jax" / "jax").iterdir())


def test_script_entry_points_import_hvs_jax_first():
    """sweeps/ and paper_figs/ scripts must import hvs_jax before jax (the flag)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    scripts = [p for d in ("sweeps", "paper_figs") for p in (root / d).glob("*.py")]
    for p in scripts:
        lines = [ln for ln in p.read_text().splitlines() if ln.startswith(("import ", "from "))]
        first_jax = next((i for i, ln in enumerate(lines) if ln.split()[1].split(".")[0] == "jax"), None)
        first_hvs = next((i for i, ln in enumerate(lines) if ln.split()[1].split(".")[0] == "hvs_jax"), None)
        if first_jax is not None:
            assert first_hvs is not None and first_hvs < first_jax, p


def test_flags_jaxlib_does_not_know_are_left_out():
    env = {}
    added = _env.set_xla_flags(env, known=set(_env.default_flags()) - {_env.FUSION_FLAG})
    assert _env.FUSION_FLAG not in env["XLA_FLAGS"]
    assert f"{_env.DEVICE_COUNT_FLAG}=" in env["XLA_FLAGS"]
    assert len(added) == len(_env.default_flags()) - 1
    assert _env.FLAG_STATUS[_env.FUSION_FLAG] == "not in this jaxlib"


def test_installed_jaxlib_knows_every_flag():
    """The locked jaxlib has all four settings (the scan reads its real libraries)."""
    assert _env._jaxlib_libraries(), "no jaxlib shared library found"
    assert _env._scan(_env._jaxlib_libraries(), list(_env.default_flags())) == set(_env.default_flags())
    assert _env._scan(_env._jaxlib_libraries(), ["--xla_no_such_flag_hvs_jax"]) == set()


def test_jaxlib_without_the_fusion_flag_imports_and_warns_once(tmp_path):
    """Simulated: the flag cache says this jaxlib build lacks the fusion-emitter flag."""
    import json

    flags = sorted(_env.default_flags())
    key = _env.flag_cache_key(_env._jaxlib_libraries())
    (tmp_path / "hvs_jax").mkdir()
    (tmp_path / "hvs_jax" / _env.FLAG_CACHE_FILE).write_text(
        json.dumps({key: {"checked": flags, "known": [f for f in flags if f != _env.FUSION_FLAG]}})
    )
    code = (
        "import hvs_jax, hvs_jax._env as e, os, jax, jax.numpy as jnp; import hvs_jax._env; "
        "print(float(jnp.arange(4.0).sum())); print(os.environ['XLA_FLAGS']); "
        "print(e.FLAG_STATUS[e.FUSION_FLAG])"
    )
    res = _run(code, XDG_CACHE_HOME=str(tmp_path), HVS_JAX_CACHE_DIR=str(tmp_path / "jaxcache"))
    total, flags_line, fate = res.stdout.strip().splitlines()[-3:]
    assert total == "6.0"
    assert _env.FUSION_FLAG not in flags_line and _env.DEVICE_COUNT_FLAG in flags_line
    assert fate == "not in this jaxlib"
    assert res.stderr.count("MJX will run 100-500x slower") == 1, res.stderr


def test_noisy_jaxlib_cache_loader_is_quieted_unless_the_user_chose_a_level():
    env = {}
    assert _env.quiet_aot_loader(env, "0.10.1") and env[_env.LOG_LEVEL_VAR] == "3"
    env = {}
    assert not _env.quiet_aot_loader(env, "0.10.2") and _env.LOG_LEVEL_VAR not in env
    assert not _env.quiet_aot_loader(env, "0.11.0")
    env = {_env.LOG_LEVEL_VAR: "0"}
    assert not _env.quiet_aot_loader(env, "0.10.1") and env[_env.LOG_LEVEL_VAR] == "0"
