"""`hvs record`: a short ball rollout's .rrd reads back with rerun's own reader and holds the
workcell, cameras, estimates and loop signals; host kinematics agree with the jitted loop;
bad input exits 2 with one line."""

import contextlib
import io

import numpy as np
import pytest
from rerun.chunk import RrdReader

from hvs_jax import cli

HORIZON_S = 2.0  # 20 ticks: enough for a Kinect detection, a plan and a boundary
ROLLOUT = 3
FK_TOL_M = 1e-4  # float32 MJX (the trace) against float64 MuJoCo C (the host)
EXPECTED = [
    "/world",
    "/world/static/table",
    "/world/static/kinect_0_body",
    "/world/bodies/shoulder_link",
    "/world/bodies/wrist_3_link/wrist_3_geom",
    "/world/bodies/tool0/touch_tip",
    "/world/bodies/target_ball/ball",
    *(f"/world/cameras/kinect_{k}" for k in range(4)),
    "/world/cameras/einh_stereo",
    "/world/target",
    "/world/tip",
    "/world/goal",
    "/world/plan",
    "/world/estimate/fused",
    "/world/estimate/etoh",
    "/world/estimate/einh",
    *(f"/world/estimate/kinect_{k}" for k in range(4)),
    "/plots/distance_m",
    "/plots/mode",
    "/plots/segments",
    "/events",
    "/rollout",
]


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    cfg = tmp_path_factory.mktemp("record") / "tiny.toml"
    cfg.write_text(f'[experiment]\nname = "ball"\nhorizon_s = {HORIZON_S}\n[planner]\nexecution = "kinematic"\n')
    return cfg


@pytest.fixture(scope="module")
def recorded(tiny_config, monkeypatch_module):
    """`hvs record ... --spawn` with no display: saves only, with a one-line note."""
    monkeypatch_module.delenv("DISPLAY", raising=False)
    monkeypatch_module.delenv("WAYLAND_DISPLAY", raising=False)
    out = tiny_config.parent / "sub" / "tiny.rrd"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli.main(["record", str(tiny_config), "--out", str(out), "--rollout", str(ROLLOUT), "--spawn"])
    return rc, err.getvalue(), out


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def _entities(path) -> dict:
    """{entity path: [chunk record batches]} of the file's recording."""
    out = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _series(batches, component) -> dict:
    """{sim_time in s: value} of one component over an entity's time-indexed chunks."""
    rows = {}
    for rb in batches:
        if "sim_time" in rb.schema.names and component in rb.schema.names:
            for t, v in zip(rb.column("sim_time").to_pylist(), rb.column(component).to_pylist()):
                rows[round(t.total_seconds(), 6)] = v
    return rows


@pytest.mark.e2e
def test_recording_reads_back_with_its_entities(recorded):
    rc, err, out = recorded
    assert rc == 0
    assert "no display" in err and "saving only" in err
    entities = _entities(out)
    assert [e for e in EXPECTED if e not in entities] == []
    # Only the simulated scene: no other tool, no parked target.
    assert not any("tip_straw" in e or "gripper" in e or "target_face" in e for e in entities)
    tip = _series(entities["/world/tip"], "Points3D:positions")
    assert sorted(tip) == pytest.approx(np.arange(int(HORIZON_S / 0.1)) * 0.1)
    mode = _series(entities["/plots/mode"], "Scalars:scalars")
    assert set(np.ravel(list(mode.values()))) <= {0.0, 1.0}


@pytest.mark.e2e
def test_planned_path_starts_at_the_traced_tip(recorded):
    """At each boundary the arm rests at the segment's start: the plan (host MuJoCo C forward
    kinematics of trajectory.sample) begins where the jitted loop's tip is."""
    entities = _entities(recorded[2])
    tip = _series(entities["/world/tip"], "Points3D:positions")
    plan = _series(entities["/world/plan"], "LineStrips3D:strips")
    assert len(plan) >= 2  # the start and at least one boundary
    for t, strips in plan.items():
        np.testing.assert_allclose(strips[0][0], tip[t][0], atol=FK_TOL_M)


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["record", "/nonexistent.toml", "--out", "x.rrd"], "config file not found"),
        (["record", "{cfg}", "--out", "{tmp}/x.txt"], "expected a .rrd file"),
        (["record", "{cfg}", "--out", "{tmp}/afile/x.rrd"], "cannot create its folder"),
        (["record", "{cfg}", "--out", "{tmp}/x.rrd", "--rollout", "22"], "ball has rollouts 0..21"),
        (["record", "{cfg}", "--out", "{tmp}/x.rrd", "--mode", "both"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, fragment, tiny_config, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    argv = [a.format(cfg=tiny_config, tmp=tmp_path) for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err
