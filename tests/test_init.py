"""``fes init``: the draft manifest finds what the committed example's manifests say, and
``fes validate`` accepts it as written."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from pipeline.init import column_roles, draft_manifest
from pipeline.session import discover_sessions, read_manifest


def _raw_copy(session: Path, dest: Path) -> Path:
    """The session's recordings without its manifest and ground truth, under the same names."""
    folder = dest / session.parent.name / session.name
    folder.mkdir(parents=True)
    for f in session.iterdir():
        if f.name not in ("session.toml", "truth.json"):
            shutil.copy2(f, folder / f.name)
    if (session.parent / "volunteer.toml").is_file():
        shutil.copy2(session.parent / "volunteer.toml", folder.parent / "volunteer.toml")
    return folder


def test_column_roles_in_english_and_portuguese():
    assert column_roles(["tempo_s", "goniometro_adc", "quadriceps_V", "alvo_graus",
                         "isquiotibiais_V", "estimulo"]) == {
        "time": "tempo_s", "angle": "goniometro_adc", "setpoint": "alvo_graus",
        "antagonist": "isquiotibiais_V", "command": "quadriceps_V", "stim": "estimulo"}
    assert column_roles(["t_s", "ângulo_graus", "tensão_V"]) == {
        "time": "t_s", "angle": "ângulo_graus", "command": "tensão_V"}


@pytest.mark.parametrize("index", [0, 1])
def test_draft_matches_the_committed_manifest(example_dir, tmp_path, index):
    session = discover_sessions(example_dir)[index]
    truth = read_manifest(session)
    folder = _raw_copy(session, tmp_path)
    draft = draft_manifest(folder)
    (folder / "session.toml").write_text(draft.text, encoding="utf-8")
    got = read_manifest(folder)  # validates: the draft is accepted as written
    assert got.volunteer == truth.volunteer
    assert [t.id for t in got.trials] == [t.id for t in truth.trials]
    for g, w in zip(got.trials, truth.trials, strict=True):
        assert (g.kind, g.muscles, g.log.name) == (w.kind, w.muscles, w.log.name)
        if w.kind == "closed_loop":
            assert g.target_deg == pytest.approx(w.target_deg)
            assert g.controller["kc"] == pytest.approx(w.controller["kc"], rel=0.02)
            assert g.controller["tc"] == pytest.approx(w.controller["tc"], rel=0.02)
        assert (g.scope is None) == (w.scope is None)
        if w.scope is not None:
            assert g.scope.format == w.scope.format and g.scope.file.name == w.scope.file.name
    assert "read from the log: check against your notes" in draft.text


def test_fes_init_writes_once_and_validate_accepts(example_dir, tmp_path):
    folder = _raw_copy(discover_sessions(example_dir)[0], tmp_path)
    fes = [sys.executable, "-m", "pipeline.cli"]
    done = subprocess.run([*fes, "init", str(folder)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "session.toml" in done.stdout + done.stderr
    text = (folder / "session.toml").read_text(encoding="utf-8")
    tomllib.loads(text)
    again = subprocess.run([*fes, "init", str(folder)], capture_output=True, text=True, check=False)
    assert again.returncode == 2 and "exists" in again.stderr and "Traceback" not in again.stderr
    assert (folder / "session.toml").read_text(encoding="utf-8") == text  # never overwritten
    ok = subprocess.run([*fes, "validate", str(tmp_path)], capture_output=True, text=True,
                        check=False)
    assert ok.returncode == 0, ok.stdout + ok.stderr


def test_hand_written_folder_without_scope(tmp_path):
    folder = tmp_path / "lab" / "P3" / "2024-01-09_left"
    folder.mkdir(parents=True)
    rows = ["tempo;angulo;tensao;alvo;estimulo"]
    rows += [f"{k * 0.1:.1f};{5 + min(k, 50) * 0.4:.2f};{min(k, 40) * 2.0:.1f};0;{int(k >= 10)}"
             .replace(".", ",") for k in range(100)]
    (folder / "ol_log.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
    (folder / "notes.txt").write_text("volunteer felt tired\n", encoding="utf-8")
    draft = draft_manifest(folder)
    (folder / "session.toml").write_text(draft.text, encoding="utf-8")
    m = read_manifest(folder)
    assert (m.volunteer, m.side, str(m.date)) == ("P3", "left", "2024-01-09")
    assert [(t.id, t.kind, t.muscles) for t in m.trials] == [("ol", "open_loop", "q")]
    assert any("notes.txt" in n for n in draft.notes)
    assert any("volunteer taken from the parent folder" in n for n in draft.notes)


def test_folder_without_logs_is_a_clear_error(tmp_path):
    from pipeline.errors import FormatError

    with pytest.raises(FormatError, match="no controller log found"):
        draft_manifest(tmp_path)


def test_draft_cli_missing_folder(tmp_path):
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "init", str(tmp_path / "nope")],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "nope" in done.stderr
    assert not Path(tmp_path / "nope").exists()
