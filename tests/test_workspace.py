"""Subject workspace: versioned artifacts, never overwritten, provenance manifest with checksums."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from submodels.errors import InputError
from workbench.report import new_figure
from workbench.workspace import (
    KINDS,
    MANIFEST_SCHEMA,
    SubjectWorkspace,
    check_subject_id,
    commit_model,
    commit_with_plot,
    import_recordings,
    sha256_file,
    sha256_path,
)


@pytest.fixture
def ws(tmp_path):
    return SubjectWorkspace(tmp_path / "root", "subject01")


def test_layout_and_empty_manifest(ws):
    for kind in KINDS:
        assert (ws.dir / kind).is_dir()
    data = json.loads(ws.manifest_path.read_text())
    assert data["schema"] == MANIFEST_SCHEMA and data["subject"] == "subject01" and data["artifacts"] == []


def test_new_versions_sit_beside_old_ones_with_provenance(ws, tmp_path):
    src = tmp_path / "input.csv"
    src.write_text("time_s\n0\n")
    paths = []
    for i in range(3):
        with ws.new_artifact("models", "model", ".json", inputs=[src], parameters={"i": i, "p": tmp_path},
                             seed=7 + i, command="test") as st:
            st.path.write_text(json.dumps({"i": i}))
        paths.append(st.final_path)
    assert [p.name for p in paths] == ["model-v001.json", "model-v002.json", "model-v003.json"]
    assert [json.loads(p.read_text())["i"] for p in paths] == [0, 1, 2]   # none overwritten
    arts = ws.artifacts("models")
    assert [a.version for a in arts] == [1, 2, 3]
    a = arts[1]
    assert a.sha256 == sha256_file(paths[1])
    assert a.inputs[0]["sha256"] == sha256_file(src)
    assert a.parameters == {"i": 1, "p": str(tmp_path)} and a.seed == 8 and a.command == "test"
    assert "numpy" in a.versions and "python" in a.versions and a.created_utc.endswith("Z")
    assert ws.latest("models", "model") == paths[2]
    assert ws.verify() == []
    paths[0].write_text("tampered")
    assert ws.verify() == ["models/model-v001.json: checksum changed since it was recorded"]


def test_failed_writer_commits_nothing(ws):
    with pytest.raises(RuntimeError):
        with ws.new_artifact("controllers", "controllers", ".json") as st:
            st.path.write_text("{half")
            raise RuntimeError("writer crashed")
    assert ws.artifacts() == [] and list((ws.dir / "controllers").iterdir()) == []
    assert list((ws.dir / ".staging").iterdir()) == []


def test_directory_artifact_and_tree_checksum(ws):
    with ws.new_artifact("runs", "run", directory=True, seed=3) as st:
        (st.path / "actors.json").write_text("{}")
        (st.path / "sub").mkdir()
        (st.path / "sub" / "m.jsonl").write_text("1\n")
    run = st.final_path
    assert run.name == "run-v001" and (run / "sub" / "m.jsonl").is_file()
    digest = sha256_path(run)
    assert ws.artifact(run).sha256 == digest
    (run / "extra.txt").write_text("x")
    assert sha256_path(run) != digest


def test_add_file_with_sidecar_and_existing_names_are_skipped(ws, tmp_path):
    src = tmp_path / "rec.csv"
    src.write_text("a\n1\n")
    side = tmp_path / "rec.json"
    side.write_text("{}")
    (ws.dir / "recordings" / "rec-v001.csv").write_text("somebody else's file")  # not in the manifest
    p = ws.add_file(src, "recordings", sidecars={".json": side})
    assert p.name == "rec-v002.csv" and p.with_suffix(".json").read_text() == "{}"
    assert (ws.dir / "recordings" / "rec-v001.csv").read_text() == "somebody else's file"
    assert ws.latest("recordings", "rec", ".csv") == p
    assert [a.path for a in ws.artifacts()] == ["recordings/rec-v002.csv", "recordings/rec-v002.json"]


def test_bad_inputs_are_named(ws, tmp_path):
    with pytest.raises(InputError, match="invalid subject id"):
        SubjectWorkspace(tmp_path, "../escape")
    with pytest.raises(InputError, match="unknown artifact kind"):
        with ws.new_artifact("plots", "x", ".png"):
            pass
    with pytest.raises(InputError, match="manifest.json missing"):
        SubjectWorkspace(tmp_path / "nowhere", "s1", create=False)
    ws.manifest_path.write_text('{"schema": "dammrl.workspace/1", "subject": "subject01", "artifacts": [{}]}')
    with pytest.raises(InputError, match=r"manifest.json, column 'artifacts\[0\].path'"):
        SubjectWorkspace(ws.root, "subject01")


def test_missing_workspace_says_how_to_create_one(tmp_path):
    with pytest.raises(InputError) as err:
        SubjectWorkspace(tmp_path / "ws", "subject13", create=False)
    text = str(err.value)
    assert text.startswith(str(tmp_path / "ws" / "subjects" / "subject13" / "manifest.json"))
    assert f"workbench identify REC.csv --workspace {tmp_path / 'ws'} --subject subject13" in text
    assert not (tmp_path / "ws").exists()                                  # asking creates nothing
    with pytest.raises(InputError, match="column '--subject': invalid subject id"):
        check_subject_id("a/b", column="--subject")


def test_artefact_and_its_plot_commit_together_or_not_at_all(ws, tmp_path):
    class Result:
        def save(self, path):
            Path(path).write_text('{"ok": 1}')

        def figure(self):
            fig = new_figure((2, 1))
            fig.subplots().plot([0, 1], [1, 0])
            return fig

    rec = tmp_path / "rec.csv"
    rec.write_text("time_s\n0\n")
    model = commit_model(ws, Result(), [rec], parameters={"structures": ["fopdt"]}, plot_format="svg")
    assert model.name == "model-v001.json" and "<svg" in model.with_suffix(".svg").read_text()[:1000]
    assert [a.path for a in ws.artifacts("models")] == ["models/model-v001.json", "models/model-v001.svg"]

    def broken_figure():
        raise RuntimeError("plotting failed")

    with pytest.raises(RuntimeError, match="plotting failed"):
        commit_with_plot(ws, "models", "model", Result().save, broken_figure, inputs=[rec])
    assert len(ws.artifacts("models")) == 2 and list((ws.dir / ".staging").iterdir()) == []
    assert not (ws.dir / "models" / "model-v002.json").exists()


def test_recordings_are_imported_once(ws, tmp_path):
    rec = tmp_path / "s.csv"
    rec.write_text("time_s\n0\n")
    (tmp_path / "s.json").write_text('{"subject": "s"}')
    first = import_recordings(ws, [rec])
    assert import_recordings(ws, [rec]) == first                            # identical bytes: reused
    assert first[0].with_suffix(".json").read_text() == '{"subject": "s"}'
    rec.write_text("time_s\n1\n")
    assert import_recordings(ws, [rec])[0].name == "rec-v002.csv"
