"""Every bad input is one line on stderr and exit 2, before any work and without leaving a
folder behind; sizes are checked before anything is built; no number stands for "nothing"."""

import numpy as np
import pytest

from hvs_jax import cli, sizes, stats
from hvs_jax import spec as spec_lib
from hvs_jax.config import ConfigError
from hvs_jax.experiments import table1, tracking

HUGE = "1" + "0" * 400  # a TOML integer no float holds
HUGER = "1" * 5000  # more digits than Python converts
GRID_KEYS = ("goal.alpha", "goal.near_m", "goal.yaw_hold_m", "master.hysteresis_m", "kinect.fov_h_deg")
GRID_1E5 = "[grid]\n" + "".join(f'"{k}" = {list(range(10))}\n' for k in GRID_KEYS)


@pytest.mark.parametrize(
    "argv, text, fragment",
    [
        (["run", "CFG"], f"[goal]\nalpha = {HUGE}\n", "too large for a float"),
        (["run", "CFG"], f"[experiment]\nrepeats = {HUGE}\n", "an integer of 401 digits is out of range"),
        (["run", "CFG"], f"[goal]\nalpha = {HUGER}\n", "has a value Python cannot read"),
        (["run", "CFG"], b"[goal]\nalpha = 0.8 # \xff\xfe\n", "is not UTF-8 text"),
        (["run", "CFG"], "[experiment]\nhorizon_s = 0.04\n", "below one tick"),
        (["run", "CFG"], "[experiment]\nrepeats = 1.5\n", "must be an integer"),
        (["table1", "--config", "CFG"], "[sim]\ntick_s = 0.1\n[experiment]\nhorizon_s = 0.01\n", "below one tick"),
        (["sweep", "CFG"], '[sweep]\nseeds = "0"\n', "sweep.seeds must be a non-empty list"),
        (["sweep", "CFG"], "[sweep]\nseeds = [4294967296]\n", "sweep.seeds must be a non-empty list"),
        (["sweep", "CFG"], "[sweep]\nseeds = []\n", "sweep.seeds must be a non-empty list"),
        (["sweep", "CFG"], "[sweep]\nmodes = []\n", "sweep.modes must be a non-empty list"),
        (["sweep", "CFG"], '[sweep]\nchunk = "16"\n', "sweep.chunk must be an integer"),
        (["sweep", "CFG"], "[sweep]\nchunk = 1e9\n", "sweep.chunk must be an integer"),
        (["sweep", "CFG"], '[sweep]\nsamples = 0\n[random]\n"goal.alpha" = [0.5, 0.9]\n', "sweep.samples"),
        (["sweep", "CFG"], f"[sweep]\nchunk = {HUGE}\n", "sweep.chunk must be an integer"),
        (["sweep", "CFG"], GRID_1E5, "10 x 10 x 10 x 10 x 10 = 100000 settings"),
    ],
)
def test_bad_input_one_line_no_folder(argv, text, fragment, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
    out = tmp_path / "new" / "out"
    argv = [str(cfg) if a == "CFG" else a for a in argv] + ["--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["bench", "--out", ""], "--out: an empty path"),
        (["bench", "--out", "/proc/self"], "--out /proc/self: not writable"),
        (["record", "configs/ball.toml", "--out", "/proc/x.rrd"], "--out /proc/x.rrd: not writable"),
        (["tracking", "--out", "OUT", "--rollouts", "1.5"], "expected a positive integer"),
    ],
)
def test_bad_out(argv, fragment, tmp_path, capsys):
    argv = [str(tmp_path / "o") if a == "OUT" else a for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []


def test_a_refusal_after_the_folder_removes_it(monkeypatch, tmp_path, capsys):
    def refuse(*a, **k):
        raise ConfigError("refused")

    monkeypatch.setattr(table1, "run", refuse)
    assert cli.main(["table1", "--out", str(tmp_path / "a" / "b")]) == 2
    assert "refused" in capsys.readouterr().err and list(tmp_path.iterdir()) == []


def test_rollouts_are_honoured_exactly_or_refused():
    cases = {"ball": 22, "bullseye": 12, "straw": 24, "hand": 12, "free": 22}
    assert table1.protocol_repeats(264, cases) == {"ball": 12, "bullseye": 22, "straw": 11, "hand": 22, "free": 12}
    with pytest.raises(ConfigError, match=r"--rollouts 2 is not .* use a multiple of 264 \(264, 528"):
        table1.protocol_repeats(2, cases)
    assert table1.protocol_repeats(44, {"ball": 22}) == {"ball": 2}


def test_memory_is_checked_from_shapes():
    assert sizes.check(1000, 5000, "x", available=10**7) == 5 * 10**6
    with pytest.raises(ConfigError, match=r"^tracking: 1000000000 rollouts need at least 5 TB of memory \(5 kB each"):
        sizes.check(10**9, 5000, "tracking")
    assert sizes.machine_bytes() > 10**8


def test_grid_size_from_lengths_not_enumeration():
    grid = {f"k{i}": list(range(100)) for i in range(10)}  # 10^20 settings: enumerating would never end
    with pytest.raises(ConfigError, match="= 100000000000000000000 settings"):
        spec_lib.grid_settings(grid)


def test_no_detection_is_no_number():
    with pytest.raises(stats.Undefined, match="detected nothing in 6 samples"):
        tracking.require_detections("hvs tracking", np.zeros((2, 3), bool), "Kinects (EtoH)")
    tracking.require_detections("hvs tracking", np.array([False, True]), "Kinects (EtoH)")
