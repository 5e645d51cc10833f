"""The `hvs` command line: bad input exits 2 with one line on stderr, never a traceback."""

import json
import subprocess
import sys

import pytest

from hvs_jax import cli


def _hvs(*args):
    return subprocess.run([sys.executable, "-m", "hvs_jax.cli", *args], capture_output=True, text=True)


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["nonsense"], "invalid choice"),
        ([], "required"),
        (["info", "--config", "/nonexistent.toml"], "config file not found"),
        (["bench"], "--out"),
        (["bench", "--out", "x", "--seed", "abc"], "integer seed"),
        (["bench", "--out", "x", "--batch", "0"], "positive integer"),
        (["info", "--set", "goal.alfa=0.7"], "unknown config key 'goal.alfa'"),
        (["info", "--set", "goal.alpha=2.0"], "'goal.alpha' = 2.0 is out of range"),
        (["info", "--set", "master.mode=both"], "is not one of hybrid, kinect_only"),
        (["info", "--set", "goal.alpha"], "expected section.key=value"),
        (["table1", "--out", "OUT", "--set", "sim.tick_s=abc"], "'sim.tick_s' must be a number"),
        (["run", "configs/ball.toml", "--out", "OUT", "--set", "experiment.repeats=0"], "out of range"),
        (["sweep", "sweeps/alpha_hysteresis.toml", "--out", "OUT", "--set", "kinect.rate_hz=0"], "out of range"),
        (["tune", "sweeps/tune_alpha_hysteresis.toml", "--out", "OUT", "--set", "x.y=1"], "unknown config key 'x.y'"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, fragment, capsys, tmp_path):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_bad_config_value_in_a_real_process(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\ntimestep_s = 5.0\n")
    res = _hvs("info", "--config", str(bad))
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [res.stderr.strip()]
    assert "sim.timestep_s" in res.stderr and "Traceback" not in res.stderr


def test_out_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(cli.UsageError, match="not a folder"):
        cli.out_dir(str(f), "table1")


def test_set_applies_to_the_config(capsys):
    assert cli.main(["info", "--json", "--set", "workcell.mount_height_m=1.7", "--set", "sim.timestep_s=0.001"]) == 0
    w = json.loads(capsys.readouterr().out)["workcell"]
    assert w["mount_height_m"] == 1.7 and w["timestep_s"] == 0.001


def test_info_json():
    res = _hvs("info", "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["workcell"]["arm_joints"][0] == "shoulder_pan"
    assert "--xla_cpu_use_fusion_emitters=false" in info["machine"]["xla_flags"]
    assert info["versions"]["mujoco"]
