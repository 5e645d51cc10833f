"""Curated semantic mutants of the paper's rules and their wiring, run against the quick tier.

Each mutant in tools/mutants.toml is one exact snippet of one file and its replacement: a
plausible bug that breaks a named rule. For each, this script checks the snippet occurs exactly
once (it fails loudly when a mutant no longer applies), writes the mutated file into a scratch
copy of the working tree, and runs pytest there: first the mutant's own test files (quick tier,
`-x`), then, if none fails, the whole quick tier (`-m "not e2e" -x`). A mutant is killed when a
test fails; the first failing test is recorded. Mutants marked `equivalent` (with the argument)
are not run. Why not mutmut or cosmic-ray: docs/testing.md, "Mutation testing".

    python tools/mutate.py                      # every mutant; the report goes to stdout
    python tools/mutate.py --only ID [ID ...]   # some mutants
    python tools/mutate.py --check              # only check every snippet applies, run nothing
    python tools/mutate.py --focused-only       # no whole-quick-tier fallback for survivors
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MUTANTS = ROOT / "tools" / "mutants.toml"
QUICK = ["-m", "not e2e", "-x", "-q", "-p", "no:cacheprovider"]
FAILED = re.compile(r"^(FAILED|ERROR) (\S+)", re.M)


def load(path: Path = MUTANTS) -> list[dict]:
    """The mutants, each checked: its keys, an id of its own, its file, a snippet found exactly once."""
    mutants = tomllib.loads(path.read_text())["mutant"]
    seen = set()
    for m in mutants:
        missing = {"id", "file", "old", "new", "rule", "tests"} - set(m)
        if missing:
            raise SystemExit(f"mutant {m.get('id', m)}: missing {sorted(missing)}")
        if m["id"] in seen:
            raise SystemExit(f"mutant {m['id']}: duplicate id")
        seen.add(m["id"])
        if m["old"] == m["new"]:
            raise SystemExit(f"mutant {m['id']}: the replacement equals the original")
        n = (ROOT / m["file"]).read_text().count(m["old"])
        if n != 1:
            raise SystemExit(f"mutant {m['id']}: its snippet occurs {n} times in {m['file']} (must be once)")
        for t in m["tests"]:
            if not (ROOT / t).is_file():
                raise SystemExit(f"mutant {m['id']}: no test file {t}")
    return mutants


def scratch_copy() -> Path:
    """The working tree's tracked and untracked (not ignored) files, copied to a temporary folder."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    dst = Path(tempfile.mkdtemp(prefix="hvs-mutants-"))
    for f in filter(None, files):
        src = ROOT / os.fsdecode(f)
        if src.is_file():
            (dst / os.fsdecode(f)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / os.fsdecode(f))
    return dst


def pytest(tree: Path, args: list[str], timeout_s: float) -> tuple[str, str | None]:
    """('killed', first failing test) or ('survived', None) or ('timeout', None)."""
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pytest", *QUICK, *args]
    try:
        r = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return "timeout", None
    if r.returncode == 0:
        return "survived", None
    if r.returncode == 5:  # no test collected: a mutant's test list deselected by the quick tier
        raise SystemExit(f"pytest collected no test: {' '.join(args)}")
    hit = FAILED.search(r.stdout)
    return "killed", hit.group(2) if hit else f"pytest exit {r.returncode}"


def run(mutants: list[dict], focused_only: bool, workers: str, timeout_s: float) -> list[dict]:
    tree = scratch_copy()
    out = []
    try:
        for m in mutants:
            if "equivalent" in m:
                out.append({"id": m["id"], "status": "equivalent", "by": None, "stage": None, "s": 0.0})
                print(f"{m['id']:<34} equivalent", flush=True)
                continue
            path = tree / m["file"]
            original = path.read_text()
            t0 = time.perf_counter()
            try:
                path.write_text(original.replace(m["old"], m["new"]))
                status, by = pytest(tree, ["-n", "0", *m["tests"]], timeout_s)
                stage = "focused"
                if status == "survived" and not focused_only:
                    status, by = pytest(tree, ["-n", workers], timeout_s)
                    stage = "quick tier"
            finally:
                path.write_text(original)
            s = time.perf_counter() - t0
            out.append({"id": m["id"], "status": status, "by": by, "stage": stage, "s": round(s, 1)})
            print(f"{m['id']:<34} {status:<9} {stage:<10} {s:6.1f} s  {by or ''}", flush=True)
    finally:
        shutil.rmtree(tree, ignore_errors=True)
    return out


def summary(results: list[dict]) -> str:
    eq = sum(r["status"] == "equivalent" for r in results)
    killed = sum(r["status"] == "killed" for r in results)
    n = len(results) - eq
    survivors = [r["id"] for r in results if r["status"] not in ("killed", "equivalent")]
    score = 100.0 * killed / n if n else 100.0
    return (
        f"{killed} of {n} non-equivalent mutants killed ({score:.1f} %), {eq} equivalent; "
        f"survived or timed out: {', '.join(survivors) or 'none'}"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="ID", help="run these mutants only")
    ap.add_argument("--check", action="store_true", help="check that every mutant applies; run nothing")
    ap.add_argument("--focused-only", action="store_true", help="run each mutant's own test files only")
    ap.add_argument("--workers", default="1", help="pytest-xdist workers of the whole-quick-tier run (-n)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds one pytest run may take")
    ap.add_argument("--json", type=Path, help="also write the results here")
    a = ap.parse_args(argv)
    mutants = load()
    if a.only:
        unknown = set(a.only) - {m["id"] for m in mutants}
        if unknown:
            raise SystemExit(f"unknown mutants: {', '.join(sorted(unknown))}")
        mutants = [m for m in mutants if m["id"] in a.only]
    if a.check:
        print(f"{len(mutants)} mutants apply, each snippet found once")
        return 0
    t0 = time.perf_counter()
    results = run(mutants, a.focused_only, a.workers, a.timeout)
    print(summary(results))
    print(f"took {time.perf_counter() - t0:.0f} s")
    if a.json:
        a.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0 if all(r["status"] in ("killed", "equivalent") for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
