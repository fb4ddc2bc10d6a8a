"""`lightfall classify`: the worked example, JSON, the plot, and one-line errors for bad input."""

import json
import subprocess
import sys

import pytest

from lightfall.cli import main

COIN = ["classify", "--shape", "disk", "--diameter", "0.02", "--thickness", "0.0015", "--density", "2700",
        "--fluid", "water"]


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_coin_text(capsys):
    code, out, err = run_cli(COIN, capsys)
    assert code == 0, err
    assert "0.1585 m/s" in out and "L4 PF (periodic fluttering" in out
    assert "I* disk" in out


def test_coin_json(capsys):
    code, out, _ = run_cli(COIN + ["--fluid-viscosity", "0.89e-6", "--json"], capsys)
    d = json.loads(out)
    assert code == 0
    assert {"U", "re", "i_star", "i_star_disk", "regime", "regime_index"} <= d.keys()
    assert d["U"] == pytest.approx(0.158, rel=0.01)
    assert d["re"] == pytest.approx(3.55e3, rel=0.02)
    assert d["i_star"] == pytest.approx(9.94e-3, rel=0.01)
    assert (d["regime"], d["regime_index"]) == ("PF", 4)


@pytest.mark.parametrize("re, i_star, regime", [("6.8e3", "2.2e-3", "PS"), ("1.2e4", "6.3e-3", "TH"), ("50", "1", "SD")])
def test_given_numbers(capsys, re, i_star, regime):
    code, out, _ = run_cli(["classify", "--re", re, "--i-star", i_star, "--json"], capsys)
    assert code == 0 and json.loads(out)["regime"] == regime


def test_plot(tmp_path, capsys):
    png = tmp_path / "coin.png"
    code, _, err = run_cli(COIN + ["--plot", str(png)], capsys)
    assert code == 0, err
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


@pytest.mark.parametrize("args, message", [
    (["--shape", "disk", "--diameter", "-0.02", "--thickness", "0.0015", "--density", "2700"], "--diameter: -0.02 must be > 0"),
    (["--shape", "disk", "--diameter", "0", "--thickness", "0.0015", "--density", "2700"], "--diameter: 0.0 must be > 0"),
    (["--shape", "disk", "--diameter", "0.02", "--thickness", "0.0015", "--density", "500"],
     "--density: 500 kg/m^3 must be > the fluid's density 997 kg/m^3 (water)"),
    (["--shape", "cube", "--diameter", "0.02"], "--shape: 'cube' is not a known shape; allowed: disk, ellipse, rectangle, leaf, mesh"),
    (["--shape", "disk", "--diameter", "0.02", "--thickness", "0.0015", "--density", "2700", "--fluid", "oil"],
     "--fluid: 'oil' is not a known fluid; allowed: air, water"),
    (["--shape", "disk", "--diameter", "inf", "--thickness", "0.0015", "--density", "2700"], "argument --diameter: 'inf' is not a finite number"),
    (["--re", "nan", "--i-star", "0.01"], "argument --re: 'nan' is not a finite number"),
    (["--re", "-3", "--i-star", "0.01"], "--re: -3.0 must be > 0"),
])
def test_bad_input_one_clear_line(capsys, args, message):
    code, out, err = run_cli(["classify", *args], capsys)
    assert code == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_outline_not_simple(tmp_path, capsys):
    f = tmp_path / "bowtie.txt"
    f.write_text("0 0\n0.02 0.02\n0.02 0\n0 0.02\n")
    code, _, err = run_cli(["classify", "--shape", "leaf", "--outline", str(f), "--thickness", "0.0003",
                            "--density", "600", "--fluid", "air"], capsys)
    assert code == 2 and "--outline: is not a simple polygon" in err


def test_no_traceback_from_the_console_script():
    out = subprocess.run([sys.executable, "-m", "lightfall", "classify", "--shape", "disk", "--diameter", "x"],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and "'x' is not a number" in out.stderr
