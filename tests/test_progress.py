"""The progress reporter (`hvs_jax.progress`): phase lines, bars that move with rate and ETA on a
terminal, one line per phase off one, silence with --quiet; and every batch command's first
phase line comes before its first batch of rollouts. No loop is compiled: `loop.run_batch` is
the fake of tests/_fake_batch.py."""

import io
import re
import sys
import threading
from pathlib import Path

import pytest

from hvs_jax import cli, loop, progress

sys.path.insert(0, str(Path(__file__).parent))
from _fake_batch import fake_run_batch  # noqa: E402


class Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self):
        return True


def frames(text: str) -> list[str]:
    """What a terminal would have shown, redraw by redraw (tqdm redraws a line after a \\r)."""
    return [f for f in text.replace("\n", "\r").split("\r") if f.strip()]


def test_a_live_bar_moves_with_a_rate_and_an_eta(monkeypatch):
    out = Terminal()
    rep = progress.Reporter(stream=out)
    assert rep.live
    monkeypatch.setattr(progress, "MININTERVAL_S", 0.0)  # draw every update
    rep.phase("compiling the loop for 44 rollouts")
    with rep.bar(8, "sweep", "rollouts") as bar:
        for _ in range(4):
            bar.update(2)
    shown = frames(out.getvalue())
    assert shown[0] == "compiling the loop for 44 rollouts"  # the phase line comes first
    counts = [f for f in shown if f.startswith("sweep:")]
    for done in (0, 2, 4, 6, 8):
        assert any(f" {done}/8 [" in f for f in counts), counts  # the bar moved through every update
    assert any("rollouts/s" in f and "<" in f for f in counts)  # rate and ETA (elapsed<remaining)


def test_a_live_bar_starts_from_what_an_earlier_run_did(monkeypatch):
    out = Terminal()
    monkeypatch.setattr(progress, "MININTERVAL_S", 0.0)
    with progress.Reporter(stream=out).bar(10, "sweep", "rollouts", initial=6) as bar:
        bar.update(4)
    counts = [f for f in frames(out.getvalue()) if f.startswith("sweep:")]
    assert " 6/10 [" in counts[0] and " 10/10 [" in counts[-1]


def test_a_live_counter_runs_while_a_phase_works(monkeypatch):
    out = Terminal()
    monkeypatch.setattr(progress, "REFRESH_S", 0.01)
    drawn = threading.Event()
    rep = progress.Reporter(stream=out)
    with rep.working("compiling"):
        for _ in range(500):  # until the counter has redrawn at least twice, at most 5 s
            if out.getvalue().count("elapsed") >= 3:
                drawn.set()
                break
            threading.Event().wait(0.01)
    assert drawn.is_set(), out.getvalue()
    assert frames(out.getvalue())[0] == "compiling"


def test_a_transient_line_shows_only_live_and_is_erased(monkeypatch):
    monkeypatch.setattr(progress, "REFRESH_S", 0.01)
    out = Terminal()
    with progress.Reporter(stream=out).transient("building ball's scenarios"):
        for _ in range(500):  # until it has redrawn, at most 5 s
            if out.getvalue().count("building") >= 2:
                break
            threading.Event().wait(0.01)
    shown = frames(out.getvalue())
    assert shown[0].startswith("building ball's scenarios  00:0") and len(shown) >= 2
    assert out.getvalue().endswith("\r") and shown[-1].startswith("building")  # the last draw, then erased
    assert not out.getvalue().rstrip("\r").split("\r")[-1].strip()  # blanked: a refusal after it stays alone
    quiet_log = io.StringIO()
    with progress.Reporter(stream=quiet_log).transient("building"):
        pass
    assert quiet_log.getvalue() == ""  # off a terminal, nothing


def test_off_a_terminal_one_line_per_phase_and_no_bar():
    out = io.StringIO()
    rep = progress.Reporter(stream=out)
    assert not rep.live
    rep.phase("table1: ball")
    with rep.bar(8, "sweep", "rollouts", initial=2) as bar:
        bar.update(6)
        assert bar.n == 8
    with rep.working("compiling"):
        pass
    assert out.getvalue() == "table1: ball\nsweep: 8 rollouts, 2 done before\ncompiling\n"


def test_quiet_says_nothing():
    for stream in (io.StringIO(), Terminal()):
        rep = progress.Reporter(stream=stream, quiet=True)
        rep.phase("x")
        with rep.bar(3, "sweep", "rollouts") as bar, rep.working("y"):
            bar.update(3)
        assert stream.getvalue() == ""


def test_a_library_user_hears_nothing_until_configured(capsys):
    progress.configure(quiet=True)  # as at import
    progress.phase("x")
    assert capsys.readouterr().err == ""
    progress.configure()
    progress.phase("y")
    assert capsys.readouterr().err == "y\n"
    progress.configure(quiet=True)


@pytest.fixture
def fake_batch(monkeypatch):
    monkeypatch.setattr(loop, "run_batch", fake_run_batch)


def test_a_sweep_says_what_it_does_before_its_first_chunk_and_quiet_silences_it(
    fake_batch, sweep_spec_path, tmp_path, capfd
):
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(tmp_path / "a")]) == 0
    err = capfd.readouterr().err
    assert err.startswith("sweep: 48 rollouts\n"), err  # the bar's line, before any chunk ran
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert capfd.readouterr().err == ""


def test_a_live_sweep_bar_moves_chunk_by_chunk(fake_batch, sweep_spec_path, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(progress, "_is_terminal", lambda stream: True)
    monkeypatch.setattr(progress, "MININTERVAL_S", 0.0)
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(tmp_path / "a")]) == 0
    counts = [f for f in frames(capsys.readouterr().err) if f.startswith("sweep:")]
    done = sorted({int(m.group(1)) for f in counts if (m := re.search(r" (\d+)/48 \[", f))})
    assert done[0] == 0 and done[-1] == 48 and len(done) >= 3, counts  # it moved, chunk by chunk


def test_hvs_run_says_what_it_runs_before_the_batch(fake_batch, tmp_path, monkeypatch):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('[experiment]\nname = "bullseye"\nhorizon_s = 1.0\n')
    calls = []

    def batch(task, ps, scs, pad_to=None):
        import jax
        import numpy as np

        calls.append(sys.stderr.getvalue())
        n = len(jax.tree.leaves(scs)[0])
        m = {k: np.zeros(n) for k in loop.Metrics.__dataclass_fields__}
        m.update(success=np.ones(n, bool), failed=np.zeros(n, bool))
        return m

    monkeypatch.setattr(loop, "run_batch", batch)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "out"), "--mode", "hybrid"]) == 0
    assert calls and calls[0].startswith("bullseye: 12 rollouts x 1 modes\n"), calls
