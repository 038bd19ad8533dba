"""The command line writes what it says it writes."""

import subprocess
import sys

from safefilter.cli import build_parser, main


def test_help_lists_the_commands():
    text = build_parser().format_help()
    for cmd in ("demo", "sbi", "sim", "finite-time", "blend", "optimal", "segway"):
        assert cmd in text


def test_sbi_writes_a_png_and_reports_areas(tmp_path, capsys):
    assert main(["sbi", "pendulum", "--vary", "horizons", "--horizons", "1,2", "--grid", "24",
                 "--out", str(tmp_path)]) == 0
    png = tmp_path / "fig4_sbi_horizons.png"
    assert png.exists() and png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "SBI area T=1" in out and "SBI area T=2" in out


def test_bad_arguments_exit_with_a_message():
    r = subprocess.run([sys.executable, "-m", "safefilter.cli", "sbi", "pendulum", "--gains", "a,b"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "gains must look like" in r.stderr
