"""Standing fuzz test of the readers and the manifest (issue 13): mutated files give a result or
the project's own error naming the file and a line or key, never another exception.

Fixed seed (``derandomize=True``) and case counts; see ``conftest.py`` for the mutations and the
oracle, ``test_fuzz_sessions.py`` for ``fes validate`` / ``fes run`` on mutated session folders.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from pipeline.ingest.controller_log import read_controller_log
from pipeline.ingest.scope import SCOPE_FORMATS
from pipeline.session import SessionManifest, read_manifest

from .conftest import fuzz_settings, manifests, mutate, mutations, outcome, write_tiny_session

LOG_FORMATS = (
    None,
    {"sep": ",", "decimal": "."},
    {"sep": ";", "decimal": ",", "encoding": "cp1252"},
    {"angle_unit": "counts"},
    {"columns": {"time": "tempo_s", "angle": "goniometro_adc", "command": "quadriceps_V"}},
)
GONIOMETER = {"deg_per_count": 0.26, "zero_count": 512.0}
LOG = ("# controller log\n"
       "t_s,angle_deg,command_vpp,setpoint_deg,antagonist_vpp,stim\n"
       + "".join(f"{0.05 * i:.2f},{5 + i * 0.5:.3f},{40.0 if 4 <= i < 14 else 0.0:.1f},20.0,0.0,"
                 f"{int(4 <= i < 14)}\n" for i in range(20)))
SEEDS = [LOG.encode(),
         LOG.replace(",", ";").replace(".", ",").encode("cp1252"),
         LOG.replace("t_s,angle_deg,command_vpp", "tempo_s,goniometro_adc,quadriceps_V").encode(),
         LOG.replace("\n", "\r\n").encode("utf-16")]
SCOPE_SEEDS = [(fmt, "\n".join(render(sep, dec).lines).encode())
               for fmt in SCOPE_FORMATS.values() for render in fmt.samples
               for sep, dec in ((",", "."), (";", ","))]


@fuzz_settings(1900)
@given(seed=st.sampled_from(SEEDS), log_format=st.sampled_from(LOG_FORMATS), ops=mutations)
def test_fuzz_controller_log(tmp_path_factory, seed, log_format, ops):
    path = tmp_path_factory.getbasetemp() / "fuzz_log.csv"
    path.write_bytes(mutate(seed, ops))
    gonio = GONIOMETER if log_format and log_format.get("angle_unit") == "counts" else None
    log = outcome(lambda: read_controller_log(path, log_format, gonio), path)
    if log is not None:
        assert log.n_rows >= 1 and np.all(np.diff(log.t_s) > 0)
        for values in (log.t_s, log.angle_deg, log.command_vpp):
            assert np.all(np.isfinite(values))


@fuzz_settings(2100)
@given(seed=st.sampled_from(SCOPE_SEEDS), ops=mutations)
def test_fuzz_scope_readers(tmp_path_factory, seed, ops):
    fmt, data = seed
    path = tmp_path_factory.getbasetemp() / "fuzz_scope.csv"
    path.write_bytes(mutate(data, ops))
    cap = outcome(lambda: fmt.read(path), path)
    if cap is not None:
        assert cap.dt_s > 0 and np.isfinite(cap.t0_s) and cap.n_times >= 1
        for ch in cap.channels.values():
            assert np.all(np.isfinite(ch.samples)) and np.all(ch.vmin <= ch.vmax)


@fuzz_settings(1000)
@given(text=manifests())
def test_fuzz_manifest(tmp_path_factory, text):
    folder = tmp_path_factory.getbasetemp() / "fuzz_manifest" / "F01" / "2020-03-02_left"
    if not (folder / "ol_log.csv").is_file():
        write_tiny_session(folder)
    toml = folder / "session.toml"
    toml.write_bytes(text)
    manifest = outcome(lambda: read_manifest(folder), toml)
    assert manifest is None or isinstance(manifest, SessionManifest)
