"""tools.fingerprint: every output file's hash, and the files two fingerprints disagree on."""

from __future__ import annotations

import json

from tools import fingerprint


def test_fingerprint_names_every_missing_new_and_changed_file(tmp_path):
    (tmp_path / "data" / "etr").mkdir(parents=True)
    (tmp_path / "data" / "etr" / "layouts.parquet").write_bytes(b"a")
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "metrics.json").write_text("{}")
    (tmp_path / "reports" / "bench").mkdir()
    (tmp_path / "reports" / "bench" / "x.json").write_text("{}")  # hand-run figures: not a stage's output
    (tmp_path / "src.py").write_text("")  # outside the output folders
    before = fingerprint.fingerprint(tmp_path)
    assert set(before) == {"data/etr/layouts.parquet", "reports/metrics.json"}
    assert fingerprint.differences(before, fingerprint.fingerprint(tmp_path)) == []
    (tmp_path / "data" / "etr" / "layouts.parquet").write_bytes(b"b")
    (tmp_path / "reports" / "metrics.json").unlink()
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "model.pt").write_bytes(b"m")
    assert fingerprint.differences(before, fingerprint.fingerprint(tmp_path)) == [
        "differs: data/etr/layouts.parquet",
        "new: models/model.pt",
        "missing: reports/metrics.json",
    ]


def test_the_command_line_compares_with_a_saved_fingerprint(tmp_path, capsys):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "a.bin").write_bytes(b"1")
    saved = tmp_path / "fp.json"
    assert fingerprint.main(["--root", str(tmp_path), "--out", str(saved)]) == 0
    assert json.loads(saved.read_text()).keys() == {"data/a.bin"}
    assert fingerprint.main(["--root", str(tmp_path), "--compare", str(saved)]) == 0
    assert "identical: 1 files" in capsys.readouterr().out
    (tmp_path / "data" / "a.bin").write_bytes(b"2")
    assert fingerprint.main(["--root", str(tmp_path), "--compare", str(saved)]) == 1
    assert "differs: data/a.bin" in capsys.readouterr().out
