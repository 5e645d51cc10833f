"""docs/fidelity.md: every row quotes the paper, names a key or code that exists, has a status,
and every config key has a row (so a key added without its fidelity row fails here).

Self-contained: the paper's text is not part of the repository, so the quotes are checked
for form only; with HVS_PAPER_TXT set to the paper's text file, `test_quotes_are_verbatim`
also checks each quoted fragment occurs in it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from hvs_jax import config as C

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "fidelity.md"
HEADER = ["id", "paper", "model", "status", "note"]
STATUSES = {"faithful", "approximated", "assumed", "TODO"}
FRAGMENT_SEP = '" … "'  # "A" … "B": one passage, the mathematics between skipped
MIN_QUOTE_CHARS = 10
ID_RE = re.compile(r"^F-(ns|[0-9]+(?:\.[0-9]+)?)-[a-z0-9]+(?:-[a-z0-9]+)*$")
SECTION_RE = re.compile(r"^## Sec\. ([0-9]+(?:\.[0-9]+)?)\b")
NOT_STATED_HEADING = "## Not stated in the paper"
KEY_RE = re.compile(r"^([a-z_]+)\.([a-z0-9_]+)(?:=(\S+))?$")
PATH_RE = re.compile(r"^((?:hvs_jax|configs|docs|tests|benchmarks)/[\w./-]+\.\w+)(?::([\w.]+))?$")
SECTIONS = {k.split(".")[0] for k in C.keys()}


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def table_rows() -> list[dict]:
    """The rows of every fidelity table (header `| id | paper | model | status | note |`),
    each with its line number and the section tag of the heading above it."""
    rows, header, tag = [], None, None
    for n, line in enumerate(DOC.read_text().splitlines(), 1):
        if line.startswith("## "):
            m = SECTION_RE.match(line)
            tag = m.group(1) if m else ("ns" if line.startswith(NOT_STATED_HEADING) else None)
        if not line.startswith("|"):
            header = None
            continue
        cells = _cells(line)
        if cells[0] == "id":
            header = cells
            continue
        if header != HEADER or set(line) <= set("|-: "):
            continue
        assert len(cells) == len(HEADER), f"fidelity.md:{n}: {len(cells)} cells, expected {len(HEADER)}"
        rows.append(dict(zip(HEADER, cells), line=n, tag=tag))
    return rows


def backticked(text: str) -> list[str]:
    return re.findall(r"`([^`]+)`", text)


def config_refs(text: str) -> list[tuple[str, str | None]]:
    """(dotted key, value or None) of each backticked `section.key[=value]` with a known section."""
    out = []
    for span in backticked(text):
        m = KEY_RE.match(span)
        if m and m.group(1) in SECTIONS:
            out.append((f"{m.group(1)}.{m.group(2)}", m.group(3)))
    return out


def path_refs(text: str) -> list[tuple[str, str | None]]:
    """(repository path, symbol or None) of each backticked `path[:symbol]`."""
    return [(m.group(1), m.group(2)) for m in map(PATH_RE.match, backticked(text)) if m]


ROWS = table_rows()


def test_doc_has_the_tables():
    tags = {r["tag"] for r in ROWS}
    for sec in ("2", "2.1", "2.2", "2.3", "2.4", "3", "3.1", "3.2", "3.3", "3.4", "3.5", "4", "ns"):
        assert sec in tags, f"no fidelity table under the heading of section {sec}"
    assert len(ROWS) >= 50


def test_ids_are_well_formed_unique_and_of_their_section():
    ids = [r["id"] for r in ROWS]
    assert len(ids) == len(set(ids)), sorted({i for i in ids if ids.count(i) > 1})
    for r in ROWS:
        m = ID_RE.match(r["id"])
        assert m, f"fidelity.md:{r['line']}: id {r['id']!r} is not F-<section>-<topic>"
        assert m.group(1) == r["tag"], f"fidelity.md:{r['line']}: {r['id']} sits under section {r['tag']}"


def test_every_row_quotes_a_sentence():
    for r in ROWS:
        q = r["paper"]
        assert q.startswith('"') and q.endswith('"'), f"{r['id']}: the paper's sentence must be in quotes"
        frags = q[1:-1].split(FRAGMENT_SEP)
        assert all(f.strip() for f in frags), f"{r['id']}: an empty quoted fragment"
        assert sum(len(f.strip()) for f in frags) >= MIN_QUOTE_CHARS, f"{r['id']}: the quote {q!r} is too short"


def test_status_is_one_of_the_four():
    for r in ROWS:
        assert r["status"] in STATUSES, f"{r['id']}: status {r['status']!r} not in {sorted(STATUSES)}"
    assert {r["status"] for r in ROWS} >= {"faithful", "approximated", "assumed"}


def test_every_row_names_a_key_or_code_path():
    for r in ROWS:
        assert config_refs(r["model"]) or path_refs(r["model"]), f"{r['id']}: names no config key or code path"


def test_every_config_key_named_exists():
    known = set(C.keys())
    text = DOC.read_text()
    for key, value in config_refs(text):
        assert key in known, f"fidelity.md names config key {key!r}, which config.py does not declare"
        if value is not None:
            choices = C.field_meta(key)["choices"]
            assert choices and value in choices, f"fidelity.md: {key}={value} is not one of {choices}"


def test_every_code_path_named_exists():
    for path, symbol in path_refs(DOC.read_text()):
        f = ROOT / path
        assert f.is_file(), f"fidelity.md names {path}, which does not exist"
        if symbol:
            src = f.read_text()
            for part in symbol.split("."):
                assert re.search(rf"\b{re.escape(part)}\b", src), f"fidelity.md: {path} has no {part!r}"


def test_every_config_key_has_a_row():
    modelled = {key for r in ROWS for key, _ in config_refs(r["model"])}
    missing = [k for k in C.keys() if k not in modelled]
    assert not missing, f"config keys with no row in docs/fidelity.md (model column): {missing}"


def test_config_sources_cite_existing_rows():
    """A `source` string that points here (`docs/fidelity.md F-...`) names rows that exist."""
    ids = {r["id"] for r in ROWS}
    for key in C.keys():
        source = C.field_meta(key)["source"]
        if "fidelity.md" in source:
            cited = re.findall(r"\bF-[A-Za-z0-9.]+(?:-[a-z0-9]+)+", source.split("fidelity.md", 1)[1])
            assert cited, f"{key}: source points at docs/fidelity.md but names no row id"
            assert set(cited) <= ids, f"{key}: source cites {sorted(set(cited) - ids)}, not rows of docs/fidelity.md"


def test_quotes_are_verbatim():
    """Each quoted fragment occurs in the paper's text (whitespace collapsed); needs HVS_PAPER_TXT."""
    path = os.environ.get("HVS_PAPER_TXT")
    if not path:
        pytest.skip("HVS_PAPER_TXT (the paper's text file) is not set")
    norm = lambda s: re.sub(r"\s+", " ", s).strip()  # noqa: E731
    paper = norm(Path(path).read_text())
    for r in ROWS:
        for frag in r["paper"][1:-1].split(FRAGMENT_SEP):
            assert norm(frag) in paper, f"{r['id']}: {frag!r} is not in the paper's text"
