"""benchmarks/results/MANIFEST.toml names every committed result file: each file has a
table (what, command, host, date, commit), each table's file exists, and each name follows
`<what>_<host>_<YYYYMMDD>.<ext>` with the table's host and date (benchmarks/README.md)."""
import pathlib
import re
import tomllib

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "results"
MANIFEST = RESULTS / "MANIFEST.toml"
FIELDS = ("what", "command", "host", "date", "commit")


def _manifest():
    return tomllib.loads(MANIFEST.read_text())


def _files():
    return {p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*")
            if p.is_file() and p != MANIFEST and "__pycache__" not in p.parts}


def test_every_result_file_has_an_entry_and_every_entry_a_file():
    entries, files = set(_manifest()), _files()
    assert not files - entries, f"files without a MANIFEST.toml entry: {sorted(files - entries)}"
    assert not entries - files, f"entries without a file: {sorted(entries - files)}"


def test_every_entry_has_the_five_fields_and_a_name_that_matches_them():
    bad = []
    for path, entry in _manifest().items():
        empty = [f for f in FIELDS if not str(entry.get(f, "")).strip()]
        if empty:
            bad.append(f"{path}: empty or missing {empty}")
            continue
        m = re.fullmatch(r"[a-z0-9_]+/[a-z0-9_]+_(cpu2|h100|h200)_(\d{8})\.[a-z]+", path)
        if not m:
            bad.append(f"{path}: not <topic>/<what>_<host>_<YYYYMMDD>.<ext>")
        elif not entry["host"].startswith(m[1] + ":") or entry["date"].replace("-", "") != m[2]:
            bad.append(f"{path}: host {entry['host'][:5]!r} / date {entry['date']} differ from the name")
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", entry["date"]) or not re.fullmatch(r"[0-9a-f]{7,40}", entry["commit"]):
            bad.append(f"{path}: date {entry['date']!r} or commit {entry['commit']!r} malformed")
    assert not bad, "\n".join(bad)
