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
    out = _run("import hvs_jax, jax; print(jax.config.jax_compilation_cache_dir)", XDG_CACHE_HOME=str(tmp_path)).stdout
    assert out.strip() == str(tmp_path / "hvs_jax" / "jax")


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
