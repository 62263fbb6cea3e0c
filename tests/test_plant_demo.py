"""The README's main command (today: the plant demo) runs and writes its plot."""

from bench_tool.cli import main


def test_demo_prints_bounce_figures_and_writes_the_plot(tmp_path, capsys):
    assert main(["demo", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "no brake pulses" in out and "brake pulses" in out
    png = tmp_path / "transients.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
