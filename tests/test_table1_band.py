"""Table 1's identification band, at stage level: the per-member Table 1 run is replaced by fake
rows (no compile), so the band's min / max, the report and bad input are checked."""

import csv
import json

import pytest

from hvs_jax import cli
from hvs_jax import config as config_lib
from hvs_jax.experiments import table1

MEMBERS = [
    {"latency_s": 0.1, "fitted": {"kinect.temporal_noise_m": 0.02}, "default": False},
    {"latency_s": 0.2, "fitted": {"kinect.temporal_noise_m": 0.01}, "default": True},
    {"latency_s": 0.3, "fitted": {"kinect.temporal_noise_m": 0.004}, "default": False},
]
# Per member (by latency): ball's success, time to goal, iterations, accuracy (None: not measured).
FAKE = {0.1: (0.9, 6.0, 3.0, None), 0.2: (0.8, 7.5, 4.0, 12.0), 0.3: (0.6, 9.0, 4.0, 20.0)}


def fake_run(cfg, seed=0, rollouts=None, progress=None):
    """One row per mode, its numbers a function of the member's latency (and so of cfg)."""
    assert cfg.kinect.temporal_noise_m in (0.02, 0.01, 0.004)  # the member's fitted value reached the run
    sr, t, it, acc = FAKE[round(cfg.kinect.latency_s, 3)]
    rows = []
    for mode in ("hybrid", "kinect_only"):
        rows.append(
            {
                "scenario": "ball",
                "mode": mode,
                "rollouts": 22,
                "success_rate": sr,
                "success_ci95_lo": sr - 0.2,
                "success_ci95_hi": min(1.0, sr + 0.1),
                "time_to_goal_s": t,
                "time_to_goal_s_ci95_lo": t - 1.0,
                "time_to_goal_s_ci95_hi": t + 1.5,
                "iterations": it,
                "iterations_ci95_lo": it - 1,
                "iterations_ci95_hi": it + 1,
                "accuracy_mm": acc,
                "accuracy_mm_ci95_lo": None if acc is None else acc - 2,
                "accuracy_mm_ci95_hi": None if acc is None else acc + 3,
                **{f"paper_{m}": (0.95 if m == "success_rate" else None) for m in table1.METRICS},
                **{f"diff_{m}": None for m in table1.METRICS},
                **{col: None for col in table1.HAND_RATES},  # the hand's rates; a ball row has none
            }
        )
    return rows


def test_band_is_the_range_over_members_beside_the_default_interval():
    per_member, brows = table1.band(config_lib.Config(), MEMBERS, run_fn=fake_run)
    assert len(per_member) == 3
    by = {(r["mode"], r["metric"]): r for r in brows}
    r = by[("hybrid", "success_rate")]
    assert (r["band_lo"], r["band_hi"]) == (0.6, 0.9)
    assert r["default"] == 0.8 and r["ci95_lo"] == pytest.approx(0.6) and r["ci95_hi"] == pytest.approx(0.9)
    assert r["member_values"] == [0.9, 0.8, 0.6] and r["paper"] == 0.95
    r = by[("kinect_only", "time_to_goal_s")]
    assert (r["band_lo"], r["band_hi"], r["ci95_lo"], r["ci95_hi"]) == (6.0, 9.0, 6.5, 9.0)
    # A member without a value is left out of the range, not counted as zero.
    r = by[("hybrid", "accuracy_mm")]
    assert (r["band_lo"], r["band_hi"]) == (12.0, 20.0) and r["member_values"] == [None, 12.0, 20.0]


def test_band_report_format(tmp_path):
    _, brows = table1.band(config_lib.Config(), MEMBERS, run_fn=fake_run)
    table1.write_band(brows, MEMBERS, tmp_path)
    md = (tmp_path / "table1_band.md").read_text().splitlines()
    assert md[0].startswith("Band over 3 family members (kinect.latency_s = 0.1, 0.2, 0.3 s)")
    assert "| ball | hybrid | success_rate | 0.60 - 0.90 | 0.80 [0.60, 0.90] | 0.95 |" in md
    assert "| ball | kinect_only | time_to_goal_s | 6.0 - 9.0 | 7.5 [6.5, 9.0] | - |" in md
    rows = list(csv.DictReader(open(tmp_path / "table1_band.csv")))
    assert len(rows) == 2 * len(table1.METRICS)
    acc = next(r for r in rows if r["mode"] == "hybrid" and r["metric"] == "accuracy_mm")
    assert acc["member_values"] == ";12;20" and acc["band_lo"] == "12.0"


def test_hvs_table1_band_end_to_end_with_fake_runs(tmp_path, monkeypatch, capsys):
    fam = tmp_path / "family.json"
    fam.write_text(json.dumps({"members": MEMBERS}))
    monkeypatch.setattr(table1, "run", fake_run)
    out = tmp_path / "band"
    assert cli.main(["table1", "--band", str(fam), "--out", str(out)]) == 0
    assert "| ball | hybrid | iterations | 3.0 - 4.0 |" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert [m["latency_s"] for m in summary["members"]] == [0.1, 0.2, 0.3] and len(summary["band"]) == 8
    assert (out / "table1.md").exists()  # the default member's Table 1


@pytest.mark.parametrize(
    "content, fragment",
    [
        (None, "family file not found"),
        ("{not json", "cannot read the family file"),
        ('{"members": []}', "has no family members"),
        ('{"members": [{"latency_s": 0.1}]}', "lacks latency_s or fitted"),
    ],
)
def test_bad_band_file_exits_2_with_one_line(tmp_path, monkeypatch, capsys, content, fragment):
    fam = tmp_path / "family.json"
    if content is not None:
        fam.write_text(content)

    def refuse(*a, **k):
        raise AssertionError("Table 1 must not run on a bad family")

    monkeypatch.setattr(table1, "run", refuse)
    assert cli.main(["table1", "--band", str(fam), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_member_config_applies_latency_and_fit():
    cfg = table1.member_config(config_lib.Config(), MEMBERS[2])
    assert cfg.kinect.latency_s == 0.3 and cfg.kinect.temporal_noise_m == 0.004
