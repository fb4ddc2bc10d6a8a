"""What the GPU's advance kernels compile to, without a GPU: registers per thread, bytes of
local memory per thread (the stack frame: spilled registers and local arrays) and bytes of
machine code, for sm_90 (H100 / H200) through the NVRTC that the warp-lang wheel ships.

For each (register cap, fast math) pair a fresh process imports ``lightfall.kernels.motion``
with LIGHTFALL_CUDA_MAX_REGISTERS and LIGHTFALL_CUDA_FAST_MATH set (they are read at import)
and compiles it ahead of time (``wp.compile_aot_module``); the figures come from the cubin's
``.nv.info`` attributes (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and its ``.text`` sections, read
with pyelftools. Names: ``kernel_build.r<cap>[.fast].<kernel>``, metrics ``registers``,
``local_bytes``, ``code_bytes``. Explains the GPU tuning figures (``advance_tuning``) where no
GPU is at hand: a local frame means loads and stores to memory in the kernel's path."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

#: .nv.info attribute codes (format EIFMT_SVAL: a symbol index and a value).
EIATTR_REGCOUNT = 0x2F
EIATTR_FRAME_SIZE = 0x11
EIFMT_SVAL = 0x04

_COMPILE = ("import sys, warp as wp; wp.config.quiet = True; wp.config.log_level = wp.LOG_WARNING; wp.init(); "
            "import lightfall.kernels.motion as m, lightfall.kernels.compacted as c; "
            "[wp.compile_aot_module(x, arch=int(sys.argv[2]), module_dir=sys.argv[1]) for x in (m, c)]")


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


def run(caps=(0, 64), fast_math=(1, 0), arch: int = 90, kernels=("advance_bodies", "advance_common", "advance_spliced", "advance_compacted"),
        repeat: int = 1) -> list[dict]:
    """One row per kernel, metric and (cap, fast math) pair; ``repeat`` is ignored (a build is
    exact)."""
    rows = []
    root = Path(__file__).resolve().parent.parent
    for cap in caps:
        for fast in fast_math:
            tag = f"r{cap}{'.fast' if fast else ''}"
            env = dict(os.environ, LIGHTFALL_CUDA_MAX_REGISTERS=str(cap), LIGHTFALL_CUDA_FAST_MATH=str(int(fast)))
            with tempfile.TemporaryDirectory(prefix="lightfall-aot-") as tmp:
                proc = subprocess.run([sys.executable, "-c", _COMPILE, tmp, str(arch)], env=env, cwd=root,
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    raise RuntimeError(f"kernel_build {tag}: {proc.stderr.strip().splitlines()[-1:]}")
                found = {}
                for cubin in Path(tmp).glob("*.cubin"):
                    found.update(cubin_kernels(cubin))
            for kernel in kernels:
                # Warp names the kernel <name>_<hash>_cuda_kernel_forward
                name = next((k for k in found if k.startswith(kernel + "_") and k.endswith("_cuda_kernel_forward")), None)
                if name is None:
                    raise RuntimeError(f"kernel_build {tag}: no {kernel} in the cubin (found {sorted(found)})")
                for metric in ("registers", "local_bytes", "code_bytes"):
                    v = float(found[name].get(metric, 0))
                    rows.append({"name": f"kernel_build.{tag}.{kernel}", "metric": metric, "value": v, "min": v,
                                 "median": v, "max": v, "max_registers": cap, "fast_math": bool(fast), "arch": arch})
    return rows


if __name__ == "__main__":
    for r in run():
        print(f"{r['name']}.{r['metric']} {r['value']:.0f}")
