"""Plots are written as PNG and PDF, from run directories and from a summary CSV."""

from pathlib import Path

import pytest
from _runs import make_results

from ablate import plots as P
from ablate import results as R
from ablate.cli import main

FIX = Path(__file__).parent / "fixtures"


def _ok(paths):
    assert {p.suffix for p in paths} == {".png", ".pdf"}
    for p in paths:
        assert p.stat().st_size > 2000, p
    png = next(p for p in paths if p.suffix == ".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_all_plots_from_run_dirs(tmp_path):
    res = R.load_runs(make_results(tmp_path / "res"))
    _ok(P.plot_infractions(res, "longest6", tmp_path / "out" / "inf"))
    _ok(P.plot_scores(res, "longest6", tmp_path / "out" / "scores", n_resamples=100))
    _ok(P.plot_weather(res, "longest6", "spatial", tmp_path / "out" / "weather"))


def test_plots_from_csv_and_cli(tmp_path, capsys):
    assert main(["plot", str(FIX / "seeds.csv"), "--out-dir", str(tmp_path), "--n-resamples", "100"]) == 0
    out = capsys.readouterr()
    assert "skipping the weather plot" in out.err               # a CSV has no per-route records
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["infractions_longest6.pdf", "infractions_longest6.png", "scores_longest6.pdf",
                     "scores_longest6.png"]
    with pytest.raises(ValueError, match="per-route"):
        P.plot_weather(R.load_csv(FIX / "seeds.csv"), "longest6", "spatial", tmp_path / "w")
    assert main(["plot", str(FIX / "seeds.csv"), "--kind", "weather", "--out-dir", str(tmp_path)]) == 2
