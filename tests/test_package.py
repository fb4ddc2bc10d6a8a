"""The installable package: lightfall.kernels is the kernels/ folder, the console script exists."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_kernels_package_is_the_kernels_folder():
    import lightfall.kernels

    assert Path(lightfall.kernels.__file__).resolve().parent == (ROOT / "kernels").resolve()


def test_console_script_and_module_entry_point():
    exe = shutil.which("lightfall", path=str(Path(sys.executable).parent))
    assert exe is not None, "the lightfall console script is not installed beside the interpreter"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("lightfall ")
    out = subprocess.run([sys.executable, "-m", "lightfall", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "classify" in out.stdout
