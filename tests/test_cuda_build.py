"""Every kernel module compiles for CUDA (sm_90, the H100/H200) through the NVRTC that the
warp-lang wheel ships, even on a machine without a GPU: CI catches a kernel that builds for the
CPU backend but not for the GPU."""

import importlib

import pytest
import warp as wp


@pytest.mark.parametrize("name", ["motion", "wind", "ode"])
def test_kernels_compile_for_sm90(name, tmp_path):
    wp.init()
    module = importlib.import_module(f"lightfall.kernels.{name}")
    wp.compile_aot_module(module, arch=90, module_dir=str(tmp_path))
    assert any(p.suffix == ".cubin" for p in tmp_path.iterdir())
