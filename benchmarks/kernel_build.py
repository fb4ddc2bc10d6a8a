"""What the GPU's advance kernel compiles to, without a GPU: registers per thread, bytes of
local memory per thread (the stack frame: spilled registers and local arrays) and bytes of
machine code, for sm_90 (H100 / H200) through the NVRTC that the warp-lang wheel ships.

For each (register cap, fast math) pair the kernel variant of
:class:`lightfall.simulation.types.LaunchOptions` (``lightfall.kernels.motion.advance_kernel``, a module
of its own) is compiled ahead of time (``wp.compile_aot_module``); the figures come from the
cubin's ``.nv.info`` attributes (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and its ``.text``
sections, read with pyelftools. Names: ``kernel_build.r<cap>[.fast].advance_bodies``, metrics
``registers``, ``local_bytes``, ``code_bytes``. Explains the GPU tuning figures
(``advance_tuning``) where no GPU is at hand: a local frame means loads and stores to memory in
the kernel's path."""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

#: .nv.info attribute codes (format EIFMT_SVAL: a symbol index and a value).
EIATTR_REGCOUNT = 0x2F
EIATTR_FRAME_SIZE = 0x11
EIFMT_SVAL = 0x04


def cubin_kernels(path: Path) -> dict:
    """{kernel name: {"registers", "local_bytes", "code_bytes"}} of one cubin."""
    from elftools.elf.elffile import ELFFile

    with open(path, "rb") as f:
        elf = ELFFile(f)
        symbols = [s.name for s in elf.get_section_by_name(".symtab").iter_symbols()]
        out: dict = {}
        for section in elf.iter_sections():
            if section.name.startswith(".text."):
                out.setdefault(section.name[len(".text."):], {})["code_bytes"] = section["sh_size"]
        data = elf.get_section_by_name(".nv.info").data()
    i = 0
    while i + 4 <= len(data):
        fmt, attr, size = data[i], data[i + 1], struct.unpack_from("<H", data, i + 2)[0]
        if fmt != EIFMT_SVAL:
            i += 4  # EIFMT_NVAL / BVAL / HVAL: the value (if any) sits in the header's last 2 bytes
            continue
        if attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and size >= 8:
            sym, value = struct.unpack_from("<II", data, i + 4)
            out.setdefault(symbols[sym], {})["registers" if attr == EIATTR_REGCOUNT else "local_bytes"] = value
        i += 4 + size
    return out


def build(options, arch: int = 90, shot: bool = False, part: str = "step") -> dict:
    """{"registers", "local_bytes", "code_bytes"} of the advance kernel built for ``options``
    (a :class:`lightfall.simulation.types.LaunchOptions`) and sm_<arch>; ``shot``: its variant with the
    user's meshes and wind volume; ``part``: the whole step, or one launch of the split step
    (``"flying"``, ``"deferred"``, ``"flying_queue"``, ``"queued"``: lightfall.kernels.motion.advance_kernel)."""
    import warp as wp

    from lightfall.kernels.motion import advance_kernel

    kernel = advance_kernel(options.fast_math, options.register_cap(shot), shot, part)
    with tempfile.TemporaryDirectory(prefix="lightfall-aot-") as tmp:
        wp.compile_aot_module(kernel.module, arch=arch, module_dir=tmp)
        found = {}
        for cubin in Path(tmp).glob("*.cubin"):
            found.update(cubin_kernels(cubin))
    # Warp names the entry point <kernel key>_<hash>_cuda_kernel_forward
    name = next((k for k in found if k.startswith(kernel.key + "_") and k.endswith("_cuda_kernel_forward")), None)
    if name is None:
        raise RuntimeError(f"kernel_build {options}: no {kernel.key} in the cubin (found {sorted(found)})")
    return {metric: float(found[name].get(metric, 0)) for metric in ("registers", "local_bytes", "code_bytes")}


def run(caps=(0, 64), fast_math=(1, 0), arch: int = 90, repeat: int = 1, shot=(0,), parts=("step",)) -> list[dict]:
    """One row per metric and (cap, fast math, shot, part); ``repeat`` is ignored (a build is
    exact). Names ``kernel_build.r<cap>[.fast][.shot].advance_bodies`` for the whole step,
    ``...advance_<part>`` for a split step's launches (``flying`` / ``deferred`` marked, flat
    only; ``flying_queue`` / ``queued``, flat or shot)."""
    import warp as wp

    from lightfall.kernels.motion import SHOT_PARTS
    from lightfall.simulation.types import LaunchOptions

    wp.config.quiet = True
    wp.init()
    rows = []
    for cap in caps:
        for fast in fast_math:
            for with_shot in shot:
                for part in parts:
                    if with_shot and part not in SHOT_PARTS:
                        continue
                    options = LaunchOptions(fast_math=bool(fast), max_registers=int(cap))
                    tag = f"r{cap}{'.fast' if fast else ''}{'.shot' if with_shot else ''}"
                    kernel = "advance_bodies" if part == "step" else f"advance_{part}"
                    for metric, v in build(options, arch, bool(with_shot), part).items():
                        rows.append({"name": f"kernel_build.{tag}.{kernel}", "metric": metric, "value": v, "min": v,
                                     "median": v, "max": v, "max_registers": cap, "fast_math": bool(fast),
                                     "arch": arch, "shot": bool(with_shot), "part": part})
    return rows


if __name__ == "__main__":
    for r in run():
        print(f"{r['name']}.{r['metric']} {r['value']:.0f}")
