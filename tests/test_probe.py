"""The probe suite of issue 38: what a new user or a hostile one does to the store, the output
folders, the spec, the disk and the environment. Each case ends in one line on stderr and exit
2 (or a clean exit 0), with the files left as they were or consistent.

No loop is compiled here: `loop.run_batch` is replaced by a fake of the same contract (its
metrics a function of the rows), so the store's logic runs on the tiny sweep of conftest.py
(48 rollouts in 3 chunks of 16) in a few seconds.
"""

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from hvs_jax import _files, cli, loop, sweep

FAKE = Path(__file__).with_name("_fake_batch.py")  # `hvs` with the fake batch, as a script
sys.path.insert(0, str(FAKE.parent))
from _fake_batch import fake_run_batch  # noqa: E402


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(loop, "run_batch", fake_run_batch)


@pytest.fixture
def spec_file(sweep_spec_path):
    return str(sweep_spec_path)


def hvs(capsys, *argv):
    """(exit status, stderr lines) of `hvs ARGV` in this process."""
    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    return rc, err.splitlines()


def one_line(capsys, *argv, fragment=""):
    """`hvs ARGV --quiet` must exit 2 with exactly one stderr line holding `fragment`; returns the line."""
    rc, lines = hvs(capsys, *argv, "--quiet")
    assert rc == 2 and len(lines) == 1, lines
    assert fragment in lines[0] and "Traceback" not in lines[0], lines[0]
    return lines[0]


def tree(folder):
    """{name: bytes} of a folder's files (a snapshot to compare with)."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def chunks_in(out):
    with sqlite3.connect(out / sweep.STORE) as con:
        return con.execute("SELECT count(*) FROM chunks").fetchone()[0]


# ------------------------------------------------------------------------- 1. the code in the fingerprint


def test_source_digest_follows_every_source_file_but_not_bytecode(tmp_path):
    pkg = tmp_path / "pkg"
    shutil.copytree(_files.PACKAGE_ROOT, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    before = _files.source_digest(pkg)
    assert before == _files.source_digest(_files.PACKAGE_ROOT)
    (pkg / "__pycache__").mkdir(exist_ok=True)
    (pkg / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"\0")
    for name in (".stats.py.swp", "stats.py~", ".DS_Store"):  # an editor's files, a file browser's
        (pkg / name).write_bytes(b"\0")
    assert _files.source_digest(pkg) == before
    (pkg / "stats.py").write_text((pkg / "stats.py").read_text() + "\n# an edit\n")
    assert _files.source_digest(pkg) != before


def test_code_identity_names_the_checkout():
    ident = _files.code_identity()
    assert len(ident["source_sha256"]) == 64
    if (_files.PACKAGE_ROOT.parent / ".git").exists() and shutil.which("git"):
        assert len(ident["commit"]) == 40 and isinstance(ident["dirty"], bool)


def test_a_resume_under_other_code_is_refused_and_fresh_starts_over(fake, spec_file, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["provenance"]["code"] == _files.code_identity()  # the summary names the code that made it
    before = tree(out)

    other = {"version": "0.1.0", "source_sha256": "f" * 64, "commit": "a" * 40, "dirty": True}
    monkeypatch.setattr(_files, "code_identity", lambda: other)  # an edit, or a git pull
    line = one_line(capsys, "sweep", spec_file, "--out", out, fragment="holds a sweep made by other code")
    now = _files.describe_code(other)
    assert f"source {summary['provenance']['code']['source_sha256'][:12]}" in line and now in line and "--fresh" in line
    assert tree(out) == before  # nothing lost, nothing mixed

    assert hvs(capsys, "sweep", spec_file, "--out", out, "--fresh")[0] == 0
    assert json.loads((out / "summary.json").read_text())["provenance"]["code"] == other
    with sqlite3.connect(out / sweep.STORE) as con:
        assert json.loads(dict(con.execute("SELECT key, value FROM meta"))["code"]) == other


def test_a_store_of_the_previous_format_is_refused(fake, spec_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0
    with sqlite3.connect(out / sweep.STORE) as con:
        fp = json.loads(con.execute("SELECT value FROM meta WHERE key = 'fingerprint'").fetchone()[0])
        fp["format"] = 1
        del fp["code"]
        con.execute("UPDATE meta SET value = ? WHERE key = 'fingerprint'", (json.dumps(fp),))
        con.execute("DELETE FROM meta WHERE key = 'code'")
    one_line(capsys, "sweep", spec_file, "--out", out, fragment="format: stored 1, now 2")


# ------------------------------------------------------------------------- 2. a command deletes only what it owns


def _folder(tmp_path, files, marker=None):
    d = tmp_path / "d"
    d.mkdir()
    for name, text in files.items():
        (d / name).write_text(text)
    if marker:
        _files.mark_folder(d, marker)
    return d


@pytest.mark.parametrize("fresh", [[], ["--fresh"]])
def test_a_sweep_never_touches_a_users_folder(fake, spec_file, tmp_path, capsys, fresh):
    """A user's results.csv and summary.json beside their own files (a scratch $HOME, `--out .`)."""
    d = _folder(tmp_path, {"results.csv": "mine\n", "summary.json": "{}\n", "notes.txt": "x\n"})
    before = tree(d)
    line = one_line(capsys, "sweep", spec_file, "--out", d, *fresh, fragment="holds files hvs sweep does not write")
    assert "notes.txt" in line and "--fresh" not in line.split(":", 2)[-1].replace("does not", "")
    assert tree(d) == before and sorted(p.name for p in d.iterdir()) == sorted(before)


def test_fresh_keeps_exports_that_have_no_store(fake, spec_file, tmp_path, capsys):
    d = _folder(tmp_path, {"results.csv": "mine\n", "summary.json": "{}\n"})
    before = tree(d)
    one_line(
        capsys, "sweep", spec_file, "--out", d, "--fresh", fragment="not a sweep store, so --fresh does not delete"
    )
    assert tree(d) == before  # refused before the claim: no marker, no lock left in the user's folder


def test_exports_without_a_store_are_refused_and_left_as_they_were(fake, spec_file, tmp_path, capsys):
    d = _folder(tmp_path, {"results.csv": "mine\n"})
    before = tree(d)
    one_line(capsys, "sweep", spec_file, "--out", d, fragment="holds a results.csv but no sweep.sqlite")
    assert tree(d) == before


@pytest.mark.parametrize("other", ["table1", "tune", "tracking", "calibrate", "bench", "run"])
def test_a_sweep_does_not_write_into_another_commands_folder(fake, spec_file, tmp_path, capsys, other):
    d = _folder(tmp_path, {"summary.json": '{"theirs": 1}\n'}, marker=other)
    before = tree(d)
    for fresh in ([], ["--fresh"]):
        one_line(capsys, "sweep", spec_file, "--out", d, *fresh, fragment=f"is the output folder of hvs {other}")
    assert tree(d) == before


def test_run_does_not_replace_a_table1_folders_table(tmp_path, capsys):
    d = _folder(tmp_path, {"table1.csv": "t\n", "table1.md": "t\n", "summary.json": "{}\n"}, marker="table1")
    before = tree(d)
    one_line(capsys, "run", "configs/ball.toml", "--out", d, fragment="is the output folder of hvs table1")
    one_line(capsys, "tracking", "--out", d, fragment="is the output folder of hvs table1")
    assert tree(d) == before


def test_a_sweeps_folder_takes_no_other_command(fake, spec_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0
    before = tree(out)
    one_line(capsys, "table1", "--out", out, fragment="is the output folder of hvs sweep")
    one_line(capsys, "record", "configs/ball.toml", "--out", out / "x.rrd", fragment="output folder of hvs sweep")
    assert tree(out) == before


def test_the_marker_names_the_command_the_spec_and_the_code(fake, spec_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0
    mark = json.loads((out / _files.MARKER).read_text())
    assert mark["command"] == "sweep" and len(mark["spec_sha256"]) == 64 and mark["code"] == _files.code_identity()


def test_an_older_output_folder_is_adopted_by_its_own_command_only(tmp_path):
    d = _folder(tmp_path, {"table1.csv": "t\n", "table1.md": "t\n", "summary.json": "{}\n", ".DS_Store": ""})
    with pytest.raises(cli.ConfigError, match="hvs tracking does not write"):
        _files.claim(d, "tracking")
    assert not (d / _files.MARKER).exists()
    assert _files.claim(d, "table1") and _files.owner(d)["command"] == "table1"
    assert not _files.claim(d, "table1")  # already its own


@pytest.mark.parametrize("text", ["not json", '{"cmd": "x"}', "[1]"])
def test_an_unreadable_marker_is_refused(tmp_path, capsys, spec_file, text):
    d = _folder(tmp_path, {_files.MARKER: text})
    one_line(capsys, "sweep", spec_file, "--out", d, fragment="is not an hvs marker")
    assert (d / _files.MARKER).read_text() == text


def test_a_refused_command_leaves_no_marker_behind(fake, spec_file, tmp_path, capsys, monkeypatch):
    d = tmp_path / "empty"
    d.mkdir()

    def refuse(*a, **k):
        raise cli.ConfigError("refused")

    monkeypatch.setattr(sweep, "run", refuse)
    one_line(capsys, "sweep", spec_file, "--out", d, fragment="refused")
    assert list(d.iterdir()) == []


def test_a_file_written_through_atomic_path_is_whole_or_not_at_all(tmp_path):
    path = tmp_path / "x.rrd"
    path.write_bytes(b"previous")
    with pytest.raises(KeyboardInterrupt):  # killed mid-write
        with _files.atomic_path(path) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert path.read_bytes() == b"previous" and [p.name for p in tmp_path.iterdir()] == ["x.rrd"]
    with _files.atomic_path(path) as tmp:
        tmp.write_bytes(b"new")
    assert path.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["x.rrd"]


# ------------------------------------------------------------------------- 3. the spec validator


def _spec(tmp_path, text):
    (tmp_path / "s.toml").write_text(text)
    return tmp_path / "s.toml"


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[sweep]\nseeds = [0, 1, 0]\n", "sweep.seeds lists 0 twice"),
        ('[sweep]\nmodes = ["hybrid", "hybrid"]\n', "sweep.modes lists 'hybrid' twice"),
        ('[sweep]\nexperiments = ["ball", "straw", "ball"]\n', "sweep.experiments lists 'ball' twice"),
        ("[sweep]\nmodes = [1]\n", "unknown mode 1"),
        ('[grid]\n"master.mode" = ["hybrid", "kinect_only"]\n', "grid.master.mode cannot vary within a sweep"),
        ('[grid]\n"experiment.name" = ["ball", "straw"]\n', "grid.experiment.name cannot vary within a sweep"),
        ('[grid]\n"experiment.repeats" = [1, 2]\n', "grid.experiment.repeats cannot vary within a sweep"),
        ('[random]\n"master.mode" = [0, 1]\n', "random.master.mode cannot vary within a sweep"),
        ('[grid]\n"kinect.rate_hz" = [10, 10.0]\n', "grid.kinect.rate_hz lists 10.0 twice"),
        ('[grid]\n"goal.alpha" = [0.5, 0.5]\n', "grid.goal.alpha lists 0.5 twice"),
        ('[random]\n"goal.alpha" = [0.5, inf]\n', "'goal.alpha' = inf is out of range"),
        ('[random]\n"goal.alpha" = [-1e308, 1e308]\n', "'goal.alpha' = -1e+308 is out of range"),
        ('[random]\n"goal.alpha" = [nan, 0.5]\n', "'goal.alpha' = nan is out of range"),
        ('[random]\n"goal.alpha" = [0.9, 0.5]\n', "low <= high"),
        ('[random]\n"goal.alpha" = [true, 0.5]\n', "must be [low, high]"),
    ],
)
def test_a_spec_the_store_or_the_loop_cannot_honour_is_refused(tmp_path, capsys, text, fragment):
    one_line(capsys, "sweep", _spec(tmp_path, text), "--out", tmp_path / "out", fragment=fragment)
    assert not (tmp_path / "out").exists()


def test_random_bounds_wider_than_a_float_are_refused(tmp_path, monkeypatch):
    """A key without bounds of its own: low and high each valid, their span not a float."""
    import hvs_jax.config as C

    real = C.replace
    monkeypatch.setattr(C, "replace", lambda cfg, o: real(cfg, {}) if "goal.alpha" in o else real(cfg, o))
    with pytest.raises(cli.ConfigError, match="spans more than a float holds"):
        sweep.load_spec(_spec(tmp_path, '[random]\n"goal.alpha" = [-1e308, 1.7e308]\n'))


def test_two_spellings_of_one_value_are_one_setting(tmp_path):
    """10 and 10.0 of a float key: one fingerprint, one chunk id (a static key names its chunks)."""
    a = sweep.load_spec(_spec(tmp_path, '[grid]\n"kinect.rate_hz" = [10, 15]\n'))
    b = sweep.load_spec(_spec(tmp_path, '[grid]\n"kinect.rate_hz" = [10.0, 15.0]\n'))
    assert a.settings == b.settings and json.dumps(a.settings) == json.dumps(b.settings)
    assert list(sweep._rows_plan(a)) == list(sweep._rows_plan(b))
    c = sweep.load_spec(_spec(tmp_path, '[grid]\n"workspace.box_min_m" = [[-1, -1, 0.0]]\n'))
    assert c.settings == ({"workspace.box_min_m": [-1.0, -1.0, 0.0]},)


# ------------------------------------------------------------------------- 4. the disk and the paths


@pytest.fixture
def reference(fake, spec_file, tmp_path_factory):
    """The tiny sweep run whole with the fake batch: its folder."""
    out = tmp_path_factory.mktemp("reference") / "out"
    assert cli.main(["sweep", spec_file, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("name", [sweep.STORE, sweep.LOCK, "results.csv", "summary.json"])
def test_a_folder_where_the_store_expects_a_file(fake, spec_file, tmp_path, capsys, name, monkeypatch):
    out = tmp_path / "out"
    (out / name).mkdir(parents=True)
    monkeypatch.setattr(loop, "run_batch", lambda *a, **k: pytest.fail("computed before refusing"))
    one_line(capsys, "sweep", spec_file, "--out", out, fragment=f"{name} is not a file")
    assert [p.name for p in out.iterdir()] == [name]


def test_a_corrupted_fingerprint(reference, spec_file, capsys):
    with sqlite3.connect(reference / sweep.STORE) as con:
        con.execute("UPDATE meta SET value = '{\"format\": 2, ' WHERE key = 'fingerprint'")
    before = tree(reference)
    one_line(capsys, "sweep", spec_file, "--out", reference, fragment="is not a readable sweep store")
    assert tree(reference) == before


def test_a_corrupted_store_page(reference, spec_file, capsys):
    data = bytearray((reference / sweep.STORE).read_bytes())
    data[4096 : 4096 * 3] = b"\xa5" * (4096 * 2)  # pages 2 and 3: the tables' roots
    (reference / sweep.STORE).write_bytes(bytes(data))
    before = tree(reference)
    line = one_line(capsys, "sweep", spec_file, "--out", reference)
    assert "sweep.sqlite" in line and ("malformed" in line or "not a readable" in line)
    assert tree(reference) == before
    assert hvs(capsys, "sweep", spec_file, "--out", reference, "--fresh")[0] == 0  # a store of its own: cleared


class FailingStore:
    """The store's connection, failing at the middle row of a chunk as SQLite does on a full disk
    (its transaction already rolled back) or a read-only folder."""

    def __init__(self, con, message):
        self._con, self._message, self._n = con, message, 0

    def execute(self, sql, *args):
        if sql.startswith("INSERT INTO rows"):
            self._n += 1
            if self._n == 8:
                self._con.execute("ROLLBACK")
                raise sqlite3.OperationalError(self._message)
        return self._con.execute(sql, *args)

    def __getattr__(self, name):
        return getattr(self._con, name)


@pytest.mark.parametrize(
    "message, advice",
    [
        ("database or disk is full", "refused the write (full, or the file size limit): free space and rerun"),
        ("attempt to write a readonly database", "cannot be written: make it writable and rerun"),
    ],
)
def test_a_full_disk_or_a_read_only_folder_mid_sweep(
    fake, reference, spec_file, tmp_path, capsys, monkeypatch, message, advice
):
    out = tmp_path / "out"
    real, calls = sweep.write_chunk, [0]

    def write_chunk(con, cid, records):
        calls[0] += 1
        real(FailingStore(con, message) if calls[0] == 2 else con, cid, records)

    monkeypatch.setattr(sweep, "write_chunk", write_chunk)
    line = one_line(capsys, "sweep", spec_file, "--out", out, fragment=message)
    assert "the store keeps 1 of 3 chunks (16 of 48 rollouts), each whole" in line and advice in line
    assert "no transaction is active" not in line and chunks_in(out) == 1

    monkeypatch.setattr(sweep, "write_chunk", real)  # space freed: the rerun resumes, nothing lost
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()


def test_a_full_disk_at_the_export_keeps_the_previous_files(reference, spec_file, capsys, monkeypatch):
    import errno
    import os

    before = tree(reference)
    real_fsync, real_csv, full = os.fsync, sweep.results_csv, []

    def fsync(fd):
        if full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    def results_csv(*a):  # the disk fills up once the chunks are stored
        full.append(True)
        return real_csv(*a)

    monkeypatch.setattr(_files.os, "fsync", fsync)
    monkeypatch.setattr(sweep, "results_csv", results_csv)
    line = one_line(capsys, "sweep", spec_file, "--out", reference, fragment="results.csv not written")
    assert "No space left on device" in line and "the store keeps 3 of 3 chunks" in line and "mounted at" in line
    assert tree(reference) == before  # the previous exports, no temporary file


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_a_folder_made_read_only_after_the_first_chunk(fake, reference, spec_file, tmp_path, capsys):
    out = tmp_path / "out"
    sweep.run(sweep.load_spec(spec_file), out, max_chunks=1)
    out.chmod(0o555)
    try:
        one_line(capsys, "sweep", spec_file, "--out", out)
        assert chunks_in(out) == 1
    finally:
        out.chmod(0o755)
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0


LONG = "a" * 300  # one path component over the 255 bytes of ext4, tmpfs, ...


@pytest.mark.parametrize(
    "argv",
    [
        ["sweep", "SPEC", "--out", f"OUT/{LONG}"],
        ["sweep", "SPEC", "--out", f"OUT/{LONG}/x"],
        ["sweep", "SPEC", "--out", f"OUT/new/{LONG}"],
        ["sweep", f"OUT/{LONG}.toml", "--out", "OUT/o"],
        ["table1", "--out", f"OUT/{LONG}"],
        ["info", "--config", f"OUT/{LONG}.toml"],
        ["run", f"OUT/{LONG}.toml", "--out", "OUT/o"],
        ["record", "configs/ball.toml", "--out", f"OUT/{LONG}.rrd"],
        ["record", "configs/ball.toml", "--out", f"OUT/{LONG}/x.rrd"],
    ],
)
def test_a_path_component_over_255_bytes(spec_file, tmp_path, capsys, argv):
    argv = [a.replace("OUT", str(tmp_path)).replace("SPEC", spec_file) for a in argv]
    one_line(capsys, *argv)
    assert list(tmp_path.iterdir()) == []


def test_a_folder_without_search_permission_as_the_system_reports_it(spec_file, tmp_path, capsys, monkeypatch):
    """As a user who is not root sees it (stat fails with EACCES), on any machine."""
    import errno
    import pathlib

    locked = tmp_path / "locked"
    locked.mkdir()
    shutil.copy(spec_file, locked / "s.toml")
    real_stat = pathlib.Path.stat

    def stat(self, **kw):
        if str(self).startswith(str(locked) + os.sep):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_stat(self, **kw)

    monkeypatch.setattr(pathlib.Path, "stat", stat)
    one_line(capsys, "sweep", locked / "s.toml", "--out", tmp_path / "o", fragment="Permission denied")
    one_line(capsys, "sweep", spec_file, "--out", locked / "o", fragment="Permission denied")
    one_line(capsys, "info", "--config", locked / "s.toml", fragment="Permission denied")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["locked"] and os.listdir(locked) == ["s.toml"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root searches any folder")
def test_a_config_or_out_in_a_folder_without_search_permission(spec_file, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    shutil.copy(spec_file, locked / "s.toml")
    locked.chmod(0o600)
    try:
        one_line(capsys, "sweep", locked / "s.toml", "--out", tmp_path / "o")
        one_line(capsys, "sweep", spec_file, "--out", locked / "o")
        one_line(capsys, "info", "--config", locked / "s.toml")
    finally:
        locked.chmod(0o755)


def test_a_file_size_limit_ulimit_f(fake, spec_file, tmp_path, capsys):
    """`ulimit -f 16` (KiB): the store cannot be created; a rerun without the limit runs whole."""
    out = tmp_path / "out"
    script = f"ulimit -f 16 && exec {sys.executable} {FAKE} sweep {spec_file} --out {out}"
    env = dict(os.environ, PYTHONPATH=str(FAKE.parents[1]))
    r = subprocess.run(["bash", "-c", script], capture_output=True, text=True, env=env)
    lines = r.stderr.splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "refused the write" in lines[0], r.stderr[-2000:]
    assert hvs(capsys, "sweep", spec_file, "--out", out)[0] == 0 and chunks_in(out) == 3


# ------------------------------------------------------------------------- 4. the environment and the values


@pytest.mark.parametrize("value", ["abc", "", "2.5", "0", "-3", "1000"])
def test_a_malformed_host_device_count_is_one_line(value, capsys, monkeypatch):
    from hvs_jax import _env

    monkeypatch.setattr(_env, "ENV_PROBLEMS", [])
    assert _env.host_device_count({"HVS_JAX_HOST_DEVICES": value}) == _env.cpu_cores()  # not used
    assert len(_env.ENV_PROBLEMS) == 1 and repr(value) in _env.ENV_PROBLEMS[0]
    one_line(capsys, "info", fragment=f"HVS_JAX_HOST_DEVICES={value!r} must be an integer in [1, ")
    assert _env.host_device_count({"HVS_JAX_HOST_DEVICES": " 3 "}) == 3


def test_a_malformed_host_device_count_at_import():
    """Read when the package is imported: --help still prints, a command exits 2 in one line."""
    env = dict(os.environ, HVS_JAX_HOST_DEVICES="abc")
    env.pop("XLA_FLAGS", None)
    run = lambda *a: subprocess.run([sys.executable, "-m", "hvs_jax.cli", *a], capture_output=True, text=True, env=env)
    r = run("--help")
    assert r.returncode == 0 and "usage: hvs" in r.stdout and r.stderr == "", r.stderr
    r = run("info")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "'abc' must be an integer" in r.stderr


def test_the_wilson_interval_is_exact_at_zero_and_at_all(tmp_path):
    from hvs_jax import stats

    assert stats.wilson(0, 22)[0] == 0.0 and stats.wilson(22, 22)[1] == 1.0
    assert 0.0 < stats.wilson(1, 22)[0] < stats.wilson(21, 22)[1] < 1.0
    spec = sweep.load_spec(_spec(tmp_path, '[sweep]\nexperiments = ["ball"]\n'))
    rows = [{"experiment": "ball", "setting": 0, "success": 0, "failed": 0, "time_to_goal_s": None}] * 5
    assert sweep.summarise(spec, rows)["experiments"]["ball"]["best"]["ci95"][0] == 0.0


DEEP = "[" * 3000 + "]" * 3000


@pytest.mark.parametrize(
    "argv, text, fragment",
    [
        (["info", "--config", "FILE"], f"a = {DEEP}\n", "nests arrays or tables too deeply"),
        (["sweep", "FILE", "--out", "OUT"], f'[grid]\n"goal.alpha" = {DEEP}\n', "nests arrays or tables too deeply"),
        (["info", "--set", f"goal.alpha={DEEP}"], None, "--set goal.alpha: the value nests"),
        (["info", "--set", "goal={alpha=0.5}"], None, "'goal' is a section: set its keys one by one"),
        (["sweep", "FILE", "--out", "OUT"], "[grid]\ngoal = [{alpha = 0.5}]\n", "'goal' is a section"),
    ],
)
def test_nesting_and_whole_sections_are_refused(tmp_path, capsys, argv, text, fragment):
    if text is not None:
        (tmp_path / "f.toml").write_text(text)
    argv = [str(tmp_path / "f.toml") if a == "FILE" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    one_line(capsys, *argv, fragment=fragment)
    assert not (tmp_path / "out").exists()


def test_trackings_size_refusal_is_its_only_line(tmp_path, capsys):
    one_line(capsys, "tracking", "--rollouts", 10**9, "--out", tmp_path / "out", fragment="tracking: 1000000000")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------- 5. the lock


def test_removing_sweep_lock_lets_no_second_writer_in(fake, reference, spec_file, capsys):
    before = tree(reference)
    with sweep.owned(reference):  # a running sweep
        (reference / sweep.LOCK).unlink()
        for fresh in ([], ["--fresh"]):
            line = one_line(capsys, "sweep", spec_file, "--out", reference, *fresh, fragment="in use by another")
            assert f"its {sweep.LOCK} was removed" in line
        assert chunks_in(reference) == 3  # --fresh deleted nothing
    before.pop(sweep.LOCK)
    assert tree(reference) == before  # all but the lock file it removed
    assert hvs(capsys, "sweep", spec_file, "--out", reference)[0] == 0  # released with its owner


def test_a_folder_held_by_another_process(fake, reference, spec_file, capsys):
    """Another process holds the folder (as a running sweep does, whatever became of sweep.lock)."""
    code = "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDONLY); fcntl.flock(fd, fcntl.LOCK_EX); "
    code += "print('held', flush=True); sys.stdin.read()"
    p = subprocess.Popen([sys.executable, "-c", code, str(reference)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert p.stdout.readline() == b"held\n"
        one_line(capsys, "sweep", spec_file, "--out", reference, "--fresh", fragment="in use by another hvs sweep")
        assert chunks_in(reference) == 3
    finally:
        p.communicate(b"")
    assert hvs(capsys, "sweep", spec_file, "--out", reference)[0] == 0


def test_a_corrupted_compilation_cache_entry_is_rewritten(tmp_path):
    """jax warned on every later run (its cache keeps an existing entry); now the entry is removed
    at the failed read, reported in one warning, and the compile's write stores a good one."""
    code = "import hvs_jax, jax, jax.numpy as jnp; print(float(jax.jit(lambda x: jnp.sin(x) * 3 + 1.25)(2.0)))"
    env = dict(os.environ, HVS_JAX_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(FAKE.parents[1]))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = lambda: subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    first = run().stdout
    (entry,) = (tmp_path / "cache").glob("jit__lambda-*-cache")
    data = bytearray(entry.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = b"\0" * 64
    entry.write_bytes(bytes(data))
    r = run()
    assert r.stdout == first and "CorruptCacheEntry" in r.stderr and "removed, rewritten" in r.stderr
    assert len(r.stderr.strip().splitlines()) <= 2  # the warning and its source line
    r = run()
    assert r.stdout == first and r.stderr == "" and entry.read_bytes() != bytes(data)


def test_a_later_calls_error_does_not_undo_an_earlier_calls_marker(fake, spec_file, tmp_path, capsys):
    """In one process (as tests and notebooks call cli.main): a folder an earlier, successful call
    marked while it held nothing else keeps its marker when a later call fails."""
    first = tmp_path / "first"
    first.mkdir()
    cli._MARKED.append(first)  # as out_dir records a folder it marked
    _files.mark_folder(first, "sweep")
    bad = _folder(tmp_path, {"results.csv": "mine\n"})
    assert cli.main(["sweep", spec_file, "--out", str(tmp_path / "second")]) == 0  # a successful call
    capsys.readouterr()  # its progress lines
    one_line(capsys, "sweep", spec_file, "--out", bad, fragment="holds a results.csv but no sweep.sqlite")
    assert (first / _files.MARKER).is_file()
