"""Stand-in stage workers for the runner tests (importable by spawned worker processes).

They keep the real stages' declared inputs and outputs (so the cache sees the real file lists)
and replace only the workers with cheap deterministic ones. Markers in a log file trigger
failures: ``CORRUPT`` a FormatError at line 3, ``BUG`` an unexpected KeyError in analyze,
``CRASH`` the death of the worker process.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import replace
from pathlib import Path

from pipeline import run as runner
from pipeline._io import dump_json, read_json
from pipeline.errors import FormatError

MANIFEST = """schema = "fes-session/1"
volunteer = "{volunteer}"
date = 2019-05-03
side = "right"
joint = "knee"

[[trials]]
id = "ol"
kind = "open_loop"
muscles = "q"
log = "ol_log.csv"

[[trials]]
id = "t01"
kind = "closed_loop"
muscles = "q"
target_deg = 30.0
controller = {{ type = "pi", kc = 2.11, tc = 3.2 }}
log = "t01_log.csv"
"""


def make_cohort(root: Path, n: int) -> list[Path]:
    folders = []
    for i in range(n):
        folder = root / f"V{i:02d}" / "2019-05-03_right"
        folder.mkdir(parents=True)
        (folder / "session.toml").write_text(MANIFEST.format(volunteer=f"V{i:02d}"))
        for trial in ("ol", "t01"):
            (folder / f"{trial}_log.csv").write_text(f"t_s,angle_deg,command_vpp\n0,{i},1\n")
        folders.append(folder)
    (root / "README.txt").write_text("loose file, ignored\n")
    return folders


def fake_ingest(*, ctx, in_files, out_files, config):  # noqa: ARG001 - worker signature
    data = b""
    for name in sorted(in_files):
        path = in_files.pop(name)
        if b"CRASH" in path.read_bytes() and multiprocessing.parent_process() is not None:
            os._exit(3)  # a worker dying without a Python exception (segfault, OOM kill)
        if b"CORRUPT" in path.read_bytes():
            raise FormatError(path, 3, "expected 3 numeric cells, found 1 (truncated row?)")
        data += name.encode() + b"\n" + path.read_bytes()
    out_files["mcap"].write_bytes(data)


def fake_analyze(*, ctx, in_files, out_files, config):
    data = in_files.pop("mcap").read_bytes()
    if b"BUG" in data:
        {}["missing"]
    doc = {"volunteer": ctx.volunteer, "session": ctx.session, "bytes": len(data),
           "gain": config["params"]["gain"] * 1.5}
    out_files["analysis"].write_text(dump_json(doc))


def fake_rerun(*, ctx, in_files, out_files, config):  # noqa: ARG001 - worker signature
    in_files.pop("mcap")
    in_files.pop("analysis")
    out_files["rrd"].write_bytes(b"rrd")


def fake_figures(*, ctx, in_files, out_files, config):  # noqa: ARG001 - worker signature
    doc = read_json(in_files.pop("analysis"))
    out_files["figures"].write_text(dump_json({"figures_of": doc["volunteer"]}))


def fake_tables(*, ctx, in_files, out_files, config):  # noqa: ARG001 - worker signature
    docs = ctx.load_docs(in_files)
    lines = ["volunteer,session,bytes,gain"] + [
        f"{d['volunteer']},{d['session']},{d['bytes']},{d['gain']}" for d in docs]
    for name in out_files:
        out_files[name].write_text("\n".join(lines) + "\n")


def fake_report(*, ctx, in_files, out_files, config):  # noqa: ARG001 - worker signature
    summary = read_json(in_files.pop("sessions"))
    failed = [s["volunteer"] for s in summary["sessions"] if s["status"] == "failed"]
    for name in [n for n in in_files if not n.startswith("analysis:")]:
        in_files.pop(name)  # the tables and the figures stage's files
    docs = ctx.load_docs(in_files)
    for name in ["index.html", "cohort.html"] + [f"{d['volunteer']}.html" for d in docs]:
        out_files[name].write_text(f"<html>{name} {len(docs)} failed: {failed}</html>")


def analyze_config(params):
    # a stand-in "gain" read from a real parameter, so that --params changes the cache key
    return {"params": {"gain": params.metrics.settling_band * 40}}


FAKES = {
    "ingest": replace(runner.STAGES["ingest"], worker=fake_ingest),
    "analyze": replace(runner.STAGES["analyze"], worker=fake_analyze, stage_config=analyze_config),
    "rerun": replace(runner.STAGES["rerun"], worker=fake_rerun),
    "figures": replace(runner.STAGES["figures"], worker=fake_figures),
    "tables": replace(runner.STAGES["tables"], worker=fake_tables),
    "report": replace(runner.STAGES["report"], worker=fake_report),
}
