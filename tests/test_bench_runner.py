"""`flowjax bench`'s report formats, without running any benchmark."""

import pytest

from flowjax._app import _cli
from flowjax._app._bench import _runner


def _rows():
    row = _runner.row
    return [
        row(
            "spline",
            "fast path",
            1.5e9,
            "point-node/s",
            baseline="NumPy",
            baseline_value=1e7,
            ratio=150.0,
            goal=">= 1e9",
            met=True,
            notes="a | b",
        ),  # fmt: skip
        row("gradient", "memory", 0.25, "GiB", met=False),
    ]


def test_markdown_table_has_one_line_per_row_and_escapes_pipes():
    text = _runner.format_markdown(_rows())
    lines = text.strip().split("\n")
    assert len(lines) == 2 + 2
    ncols = lines[0].count("|")
    assert all(line.count("|") - line.count("\\|") == ncols for line in lines)
    assert "| 1.50e+09 | point-node/s | 150 | NumPy |" in lines[2]
    assert lines[2].endswith("| yes | a \\| b |")
    assert "| NO |" in lines[3] and "| - |" in lines[3]


def test_bench_cli_writes_markdown_and_json(monkeypatch, tmp_path, capsys):
    import json

    monkeypatch.setattr(_runner, "peak_flops", lambda: 1.0)
    monkeypatch.setattr(_runner, "_run_one", lambda name, quick: _rows())
    md, js = tmp_path / "out" / "bench.md", tmp_path / "out" / "bench.json"
    assert _cli.main(["bench", "--suite", "spline", "--markdown", str(md), "--json", str(js)]) == 0
    assert md.read_text() == _runner.format_markdown(_rows())
    assert json.loads(js.read_text())["rows"][0]["ratio"] == 150.0
    assert "wrote" in capsys.readouterr().out


def test_bench_cli_refuses_an_unwritable_output_before_running(monkeypatch, tmp_path, capsys):
    ran = []
    monkeypatch.setattr(_runner, "_run_one", lambda name, quick: ran.append(name) or _rows())
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = _cli.main(["bench", "--suite", "spline", "--markdown", str(blocker / "bench.md")])
    assert code != 0
    assert "bench.md" in capsys.readouterr().err
    assert ran == []


def test_unknown_suite_is_named():
    with pytest.raises(ValueError, match="nonsense"):
        _runner.run_suites(["nonsense"])
