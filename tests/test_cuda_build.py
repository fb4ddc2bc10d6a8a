"""Every kernel module compiles for CUDA (sm_90, the H100/H200) through the NVRTC that the
warp-lang wheel ships, even on a machine without a GPU: CI catches a kernel that builds for the
CPU backend but not for the GPU."""

import importlib

import pytest
import warp as wp

from benchmarks.kernel_build import build
from lightfall.kernels.motion import SPLIT_PARTS
from lightfall.simulation.types import QUEUED_REGISTERS, LaunchOptions

#: An ahead-of-time build takes seconds a module: in the full suite, not the quick one.
pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", ["motion", "wind", "ode", "output"])
def test_kernels_compile_for_sm90(name, tmp_path):
    wp.init()
    module = importlib.import_module(f"lightfall.kernels.{name}")
    wp.compile_aot_module(module, arch=90, module_dir=str(tmp_path))
    assert any(p.suffix == ".cubin" for p in tmp_path.iterdir())


def test_advance_kernel_variants_compile_for_sm90(tmp_path):
    """The advance kernel of the default launch options and of a precise, register-capped one:
    each a module of its own (built once per pair), each compiling to its own cubin."""
    from lightfall.kernels.motion import advance_kernel

    wp.init()
    kernels = [advance_kernel(o.fast_math, o.register_cap(False))
               for o in (LaunchOptions(), LaunchOptions(fast_math=False, max_registers=64))]
    assert kernels[0] is advance_kernel(True, 0)  # the flat kernel's default: uncapped (DEFAULT_REGISTER_CAPS)
    assert kernels[0].module is not kernels[1].module
    assert kernels[0].module.options["fast_math"] and not kernels[1].module.options["fast_math"]
    for i, kernel in enumerate(kernels):
        out = tmp_path / str(i)
        wp.compile_aot_module(kernel.module, arch=90, module_dir=str(out))
        assert any(p.suffix == ".cubin" for p in out.iterdir())


def test_split_step_kernels_compile_for_sm90(tmp_path):
    """The split step's kernels (LaunchOptions.split 'mark' and 'queue'), each a module of its
    own: the common step's kernel (still air), uncapped (the default), takes at most 80
    registers and no local memory (the point of running it on its own); the rest keeps no local
    frame either (the rare functions inlined: a function of its own took Bodies, Database,
    MotionConstants and Pile by value, a 7.4 KB stack frame copied at every call)."""
    wp.init()
    for split in ("mark", "queue"):
        first, rest = SPLIT_PARTS[split]
        common = build(LaunchOptions(split=split), 90, False, first)
        # at most 80 registers: three blocks of 256 threads a multiprocessor (the rest: one)
        assert common["registers"] <= 80 and common["local_bytes"] == 0, (split, common)
        rest_kernel = build(LaunchOptions(split=split), 90, False, rest)
        assert rest_kernel["code_bytes"] > common["code_bytes"]
        assert rest_kernel["local_bytes"] <= 64, (split, rest_kernel)
    # in the grid's wind the common step carries and tilts the body: still no local memory, and
    # half the rest's registers at most (two blocks a multiprocessor where the rest has one)
    windy = build(LaunchOptions(split="queue"), 90, False, "flying_queue_wind")
    assert windy["local_bytes"] == 0 and windy["registers"] <= 128, windy
    # the splices' own launch ('splice': the flying bodies' splices apart from the rest): no
    # local memory, and at most 128 registers in still air (two blocks a multiprocessor where
    # the rest has one; QUEUED_REGISTERS sizes its launch from this build)
    spliced = build(LaunchOptions(split="splice"), 90, False, SPLIT_PARTS["splice"][1])
    assert spliced["local_bytes"] == 0 and spliced["registers"] <= 128, spliced
    assert spliced["registers"] <= QUEUED_REGISTERS["spliced"], spliced
    # in the grid's wind, on the flat ground and in a shot (which samples a wind volume there
    # too): within what sizes its launch
    for shot in (False, True):
        windy_splices = build(LaunchOptions(split="splice"), 90, shot, "spliced_wind")
        assert windy_splices["registers"] <= QUEUED_REGISTERS["spliced_wind"], (shot, windy_splices)


def test_shot_common_step_kernel_is_small_for_sm90():
    """The shot's queued split: its common step (a body clear of every mesh) compiles to a
    small kernel with no local memory, apart from the shot's whole step, which keeps the mesh
    queries' stacks (local memory) and the compiler's most registers."""
    wp.init()
    common = build(LaunchOptions(split="queue"), 90, True, "flying_queue")
    assert common["registers"] <= 96 and common["local_bytes"] == 0, common
    rest = build(LaunchOptions(split="queue"), 90, True, "queued")
    assert rest["local_bytes"] > 0 and rest["code_bytes"] > 4 * common["code_bytes"], rest


def test_splices_ahead_kernels_compile_small_for_sm90():
    """The split "ahead" (LaunchOptions.split): its common kernel on the flat ground, where the
    bodies whose splices were committed end their steps too, at AHEAD_REGISTER_CAP keeps no
    local memory (three blocks of 256 threads a multiprocessor), a shot's (still air) at most
    two words a thread (six blocks of 128 instead of five uncapped); its first launch, the splices
    committed, flat and in a shot, keeps none either and stays within the registers that size
    its launch (QUEUED_REGISTERS); at AHEAD_SPLICE_REGISTER_CAP, its default, it spills at most
    two words a thread, flat and in a shot."""
    from lightfall.simulation.types import AHEAD_REGISTER_CAP, AHEAD_SPLICE_REGISTER_CAP

    wp.init()
    common = build(LaunchOptions(split="ahead", max_registers=AHEAD_REGISTER_CAP), 90, False, "flying_ahead")
    assert common["registers"] <= AHEAD_REGISTER_CAP and common["local_bytes"] == 0, common
    shot_common = build(LaunchOptions(split="ahead", max_registers=AHEAD_REGISTER_CAP), 90, True, "flying_ahead")
    assert shot_common["registers"] <= AHEAD_REGISTER_CAP and shot_common["local_bytes"] <= 8, shot_common
    for shot in (False, True):
        first = build(LaunchOptions(split="ahead"), 90, shot, "ahead")
        assert first["local_bytes"] == 0 and first["registers"] <= QUEUED_REGISTERS["ahead"], (shot, first)
    for shot in (False, True):
        capped = build(LaunchOptions(split="ahead", max_registers=AHEAD_SPLICE_REGISTER_CAP), 90, shot, "ahead")
        assert capped["registers"] <= AHEAD_SPLICE_REGISTER_CAP and capped["local_bytes"] <= 8, (shot, capped)


def test_shot_near_kernels_compile_small_for_sm90():
    """A shot's steps near a mesh (lightfall.kernels.motion.near_step) have a launch of their
    own: its kernel, in still air and in wind, under "queue" and "ahead", holds under two fifths
    of the rest's code and stays within the registers that size its launch (QUEUED_REGISTERS),
    below the rest's (at least as many of its threads, each waiting on its queries, on a
    multiprocessor)."""
    from lightfall.simulation.types import queued_launch

    wp.init()
    rest = build(LaunchOptions(split="queue"), 90, True, "queued")
    for part in ("near", "near_wind", "near_ahead", "near_ahead_wind"):
        near = build(LaunchOptions(split="queue"), 90, True, part)
        assert near["registers"] <= QUEUED_REGISTERS[part], (part, near)
        assert 5 * near["code_bytes"] < 2 * rest["code_bytes"], (part, near, rest)
        # (threads a multiprocessor holds: at least the rest's, on fewer registers)
        assert near["registers"] < rest["registers"]
        assert queued_launch(near["registers"], 256, 1)[1] >= queued_launch(rest["registers"], 256, 1)[1]
