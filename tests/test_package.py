"""The installable package: lightfall.kernels is the kernels/ folder, the console script exists."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import lightfall

ROOT = Path(__file__).resolve().parents[1]

#: These check the install of this checkout (``pip install -e``, the README's commands); a run
#: against a wheel installed elsewhere (the GPU machine's, benchmarks/gpu_run.sh) skips them.
from_checkout = pytest.mark.skipif(not Path(lightfall.__file__).resolve().is_relative_to(ROOT),
                                   reason="lightfall is installed from a wheel, not from this checkout")


@from_checkout
def test_kernels_package_is_the_kernels_folder():
    import lightfall.kernels

    assert Path(lightfall.kernels.__file__).resolve().parent == (ROOT / "kernels").resolve()


@from_checkout
def test_console_script_and_module_entry_point():
    exe = shutil.which("lightfall", path=str(Path(sys.executable).parent))
    assert exe is not None, "the lightfall console script is not installed beside the interpreter"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("lightfall ")
    out = subprocess.run([sys.executable, "-m", "lightfall", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "classify" in out.stdout


def test_readme_scene_example_is_a_valid_scene(tmp_path):
    """The scene a newcomer copies from the README's front page parses (every key known, every
    value in range) and describes what it says: 2000 leaves in a 3 m/s wind."""
    import re
    from pathlib import Path

    from lightfall.scene.schema import load_scene

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    block = re.search(r"```toml\n(.*?)```", readme, re.S)
    assert block, "the README shows a scene"
    path = tmp_path / "readme.toml"
    path.write_text(block.group(1))
    scene = load_scene(path)
    assert scene.total_count == 2000 and scene.emitters[0].name == "leaves"
    assert scene.wind is not None and scene.wind.speed == 3.0


def test_a_command_loads_only_its_own_module():
    """``lightfall <command>`` registers (imports) only that command's module, so a light command
    (classify) does not load the writer, the farm or the live view; ``--help`` registers them all."""
    code = ("import sys; from lightfall.cli import build_parser; build_parser(sys.argv[1:]); "
            "print(' '.join(m for m in sys.modules if m.startswith('lightfall.')))")
    one = subprocess.run([sys.executable, "-c", code, "classify", "--re", "1e4"], capture_output=True, text=True)
    every = subprocess.run([sys.executable, "-c", code, "--help"], capture_output=True, text=True)
    assert one.returncode == 0 and every.returncode == 0, one.stderr + every.stderr
    loaded, all_loaded = set(one.stdout.split()), set(every.stdout.split())
    assert "lightfall.cli.classify" in loaded and "lightfall.output.farm" not in loaded
    assert {"lightfall.cli.run", "lightfall.cli.view", "lightfall.output.farm"} <= all_loaded
