"""The example cohort's outputs reproduce the committed goldens (issue 11 acceptance).

``tests/data/golden/`` holds ``analysis.json`` of both example sessions, ``trials.csv`` and
``correlations.csv`` as ``fes run datasets/example`` wrote them (see its README). The run here
goes through the same stages and writers; analysis.json is compared as parsed JSON and the CSVs
as text, ignoring only the tool version. Run this file as a script with ``--regenerate`` to
rewrite the goldens after an intended change (and say why in the commit).
"""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

GOLDEN = Path(__file__).resolve().parent / "data" / "golden"


def _name(doc) -> str:
    return f"{doc['volunteer']}_{doc['session']}.analysis.json"


def _without_version(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k != "version"}


def _csv_rows(text: str) -> list[list[str]]:
    """The CSV's cells as written (strings), the ``version`` column dropped."""
    rows = list(csv.reader(io.StringIO(text)))
    drop = rows[0].index("version") if "version" in rows[0] else None
    return [[c for i, c in enumerate(r) if i != drop] for r in rows]


def _tables_text(docs) -> dict[str, str]:
    from pipeline.report.tables import correlation_table, csv_text, trials_table

    return {"trials.csv": csv_text(trials_table(docs)),
            "correlations.csv": csv_text(correlation_table(docs))}


def test_analysis_documents_match_the_goldens(example_analyzed):
    _, made = example_analyzed
    docs = [doc for _, doc in made]
    assert sorted(_name(d) for d in docs) == sorted(p.name for p in GOLDEN.glob("*.analysis.json"))
    for doc in docs:
        golden = json.loads((GOLDEN / _name(doc)).read_text(encoding="utf-8"))
        assert _without_version(doc) == _without_version(golden), _name(doc)


def test_tables_match_the_goldens(example_analyzed):
    _, made = example_analyzed
    for name, text in _tables_text([doc for _, doc in made]).items():
        golden = (GOLDEN / name).read_text(encoding="utf-8")
        assert _csv_rows(text) == _csv_rows(golden), name
        # Line endings and quoting are part of the output too.
        assert text.count("\n") == golden.count("\n"), name


def _regenerate() -> None:  # pragma: no cover - a maintenance command
    import tempfile

    from pipeline._io import dump_json
    from pipeline.analyze import analyze_session
    from pipeline.ingest import ingest_session
    from pipeline.session import discover_sessions, read_manifest
    from pipeline.store import read_session

    docs = []
    with tempfile.TemporaryDirectory() as tmp:
        for folder in discover_sessions(GOLDEN.parents[2] / "datasets" / "example"):
            manifest = read_manifest(folder)
            path = Path(tmp) / f"{manifest.volunteer}_{manifest.name}.mcap"
            ingest_session(manifest, path)
            text = dump_json(analyze_session(read_session(path)))
            docs.append(json.loads(text))
            (GOLDEN / _name(docs[-1])).write_text(text, encoding="utf-8")
    for name, text in _tables_text(docs).items():
        (GOLDEN / name).write_text(text, encoding="utf-8")


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit("usage: python tests/test_golden.py --regenerate")
    _regenerate()
