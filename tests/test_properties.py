"""Property-based (hypothesis): generated config files and sweep specs, valid and invalid.

Valid -> the config loads and a tiny rollout batch runs with it; invalid -> exit 2, one line
on stderr, no folder left. Only traced values vary, so one compiled loop (the bulls-eye
batch of tests/test_sweep.py: 6 s, kinematic, 16 rollouts) serves every example.
"""

import json
import sqlite3
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from hvs_jax import cli, loop, sweep
from hvs_jax import config as C
from hvs_jax.experiments import servo

BASE = '[experiment]\nhorizon_s = 6.0\n[planner]\nexecution = "kinematic"\nplanning = "parallel"\n'
TRACED = ("goal.alpha", "goal.near_m", "master.hysteresis_m", "kinect.temporal_noise_m", "stereo.depth_noise_m")
CHUNK = 16
FEW = settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
RUNS = settings(FEW, max_examples=3, phases=[Phase.explicit, Phase.reuse, Phase.generate])  # rollouts: no shrinking
MANY = settings(FEW, max_examples=40)  # refusals cost milliseconds


def _bounds(key):
    m = C.field_meta(key)
    return m["lo"], m["hi"]


def _toml(values: dict) -> str:
    """A config file: BASE, then each dotted key in its section."""
    sections = {}
    for k, v in values.items():
        sec, leaf = k.split(".")
        sections.setdefault(sec, []).append(f"{leaf} = {v}")
    return BASE + "".join(f"[{s}]\n" + "\n".join(lines) + "\n" for s, lines in sections.items())


valid_values = st.fixed_dictionaries(
    {}, optional={k: st.floats(*_bounds(k), allow_nan=False).map(repr) for k in TRACED}
)


@st.composite
def invalid_configs(draw):
    """(file bytes, what is wrong): a valid file with one defect."""
    values = draw(valid_values)
    key = draw(st.sampled_from(TRACED))
    lo, hi = _bounds(key)
    defect = draw(
        st.sampled_from(["above", "below", "type", "unknown", "huge", "utf8", "syntax", "tick", "repeats", "nan"])
    )
    if defect == "above":
        values[key] = repr(draw(st.floats(hi, 1e300, exclude_min=True)))
    elif defect == "below":
        values[key] = repr(draw(st.floats(-1e300, lo, exclude_max=True)))
    elif defect == "type":
        values[key] = draw(st.sampled_from(['"0.5"', "true", "[0.5]", "{ a = 1 }"]))
    elif defect == "unknown":
        values[key.split(".")[0] + ".bogus_m"] = "0.5"
    elif defect == "huge":
        values[key] = "9" * draw(st.integers(310, 6000))
    elif defect == "nan":
        values[key] = draw(st.sampled_from(["nan", "inf", "-inf"]))
    text = _toml(values).encode()
    if defect == "utf8":
        text += b"# " + draw(st.sampled_from([b"\xff", b"\xc3\x28", b"\xe2\x82"])) + b"\n"
    elif defect == "syntax":
        text += b"[goal]\nalpha =\n"
    elif defect == "tick":
        text = text.replace(b"horizon_s = 6.0", f"horizon_s = {draw(st.floats(1e-6, 0.0999))!r}".encode())
    elif defect == "repeats":
        text = text.replace(b"horizon_s = 6.0", b"horizon_s = 6.0\nrepeats = " + draw(st.sampled_from([b"1.5", b"0"])))
    return text, defect


@pytest.fixture(scope="module")
def bullseye():
    cfg = C.from_dict({"experiment": {"horizon_s": 6.0}, "planner": {"execution": "kinematic", "planning": "parallel"}})
    return servo.build("bullseye", cfg, seed=0)


@pytest.mark.e2e
@RUNS
@given(values=valid_values)
def test_valid_config_runs(bullseye, values):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "c.toml"
        path.write_text(_toml(values))
        cfg = C.load(path)
    for k, v in values.items():
        assert C.get(cfg, k) == float(v)
    assert cfg.experiment == bullseye.task.wc.config.experiment  # static keys as compiled
    n = len(bullseye.labels)
    p = loop.with_mode(loop.default_params(cfg), "hybrid")
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), p)
    m = loop.run_batch(bullseye.task, p, bullseye.scenarios, pad_to=CHUNK)
    assert m["success"].shape == (n,)
    assert np.all((m["time_to_goal_s"] >= 0) & (m["time_to_goal_s"] <= 6.0 + 1e-3))


@MANY
@given(case=invalid_configs())
def test_invalid_config_exits_2(case, capsys):
    text, defect = case
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "c.toml"
        path.write_bytes(text)
        out = Path(d) / "new" / "out"
        assert cli.main(["run", str(path), "--out", str(out)]) == 2, defect
        assert not (Path(d) / "new").exists(), defect
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hvs: error: ") and "Traceback" not in err, (defect, err)


def _spec(seeds, chunk, modes, alphas) -> str:
    return (
        f'[sweep]\nexperiments = ["bullseye"]\nmodes = {modes}\nseeds = {seeds}\nchunk = {chunk}\n'
        f'config = "base.toml"\n[grid]\n"goal.alpha" = {alphas}\n'
    )


valid_specs = st.tuples(
    st.lists(st.integers(0, 1), min_size=1, max_size=2, unique=True),
    st.lists(st.floats(0.3, 1.0).map(lambda x: round(x, 3)), min_size=1, max_size=2, unique=True),
)
bad_seeds = st.sampled_from(["[]", "[-1]", "[4294967296]", '["0"]', "[0.5]", "0", "[true]", f"[{'9' * 400}]"])
bad_chunks = st.sampled_from(["0", "-3", '"16"', "1.5", "1e9", "1048577", "9" * 400, "[16]"])
bad_modes = st.sampled_from(["[]", '["bogus"]', '"hybrid"', "[1]"])
bad_alphas = st.sampled_from(["[]", "[2.0]", "[0.0]", '["x"]', "0.5", "[nan]", f"[{'9' * 400}]"])


@st.composite
def invalid_specs(draw):
    seeds, chunk, modes, alphas = "[0]", "16", '["hybrid"]', "[0.8]"
    which = draw(st.sampled_from(["seeds", "chunk", "modes", "alphas"]))
    seeds = draw(bad_seeds) if which == "seeds" else seeds
    chunk = draw(bad_chunks) if which == "chunk" else chunk
    modes = draw(bad_modes) if which == "modes" else modes
    alphas = draw(bad_alphas) if which == "alphas" else alphas
    return _spec(seeds, chunk, modes, alphas), which


@FEW
@given(spec=valid_specs)
def test_valid_sweep_spec_is_planned_and_stored(spec):
    """The validating layer and the store (no chunk run: test_valid_config_runs runs the rollouts)."""
    seeds, alphas = spec
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "base.toml").write_text(BASE)
        (Path(d) / "s.toml").write_text(_spec(seeds, CHUNK, '["hybrid"]', alphas))
        s = sweep.load_spec(Path(d) / "s.toml")
        assert s.seeds == tuple(seeds) and [x["goal.alpha"] for x in s.settings] == alphas
        summary = sweep.run(s, Path(d) / "out", max_chunks=0)
        total = 12 * len(seeds) * len(alphas)
        assert summary["rollouts"] == {"done": 0, "total": total} and not summary["complete"]
        with sqlite3.connect(Path(d) / "out" / sweep.STORE) as con:
            stored = json.loads(con.execute("SELECT value FROM meta").fetchone()[0])
        assert stored["seeds"] == seeds and stored["settings"] == [{"goal.alpha": a} for a in alphas]


@MANY
@given(case=invalid_specs())
def test_invalid_sweep_spec_exits_2(case, capsys):
    text, which = case
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "base.toml").write_text(BASE)
        (Path(d) / "s.toml").write_text(text)
        assert cli.main(["sweep", str(Path(d) / "s.toml"), "--out", str(Path(d) / "new" / "out")]) == 2, which
        assert not (Path(d) / "new").exists(), which
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hvs: error: ") and "Traceback" not in err, (which, err)
