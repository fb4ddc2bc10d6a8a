"""The GPU's advance kernel under register caps, fast math, block sizes and bodies grouped or
mixed, and the flat step in one launch or split, side by side: for each (cap, fast math, block,
split) a
:class:`lightfall.simulation.types.LaunchOptions` (CUDA ``__maxnreg__``, 0 = the compiler's choice; each
(cap, fast math) pair a kernel module of its own, built on first use), :mod:`benchmarks.advance`
is timed for each step (``fps_values``) and grouping. Names:
``advance_tune[_wind].r<cap>[.fast].b<block>[.split-<way>[.rest-r<cap>][.overlap<k>]][.fps<f>].<grouped|mixed>.<n>``
(fps named when not 60, the split when not "none": LaunchOptions.split, its second launch's cap
when not the first's: rest_max_registers, its ranges when more than one: LaunchOptions.overlap; a
cap < 0 in ``caps`` or ``rest_caps`` stands for None, TOML having no null: the defaults, named
``rdefault``). GPU only."""

from __future__ import annotations

import sys


def run(device="cuda:0", n_values=(4_000_000,), caps=(0, 64, 96), fast_math=(1, 0), block_dims=(256,),
        frames: int = 50, repeat: int = 2, warmup_frames: int = 300, fps_values=(60.0,),
        grouping=(True, False), splits=("none",), rest_caps=(None,), wind: bool = False,
        overlaps=(1,)) -> list[dict]:
    """Every cap with every ``fast_math``, block size, split, fps and ``grouping`` (group_bodies);
    a split with every ``rest_caps`` (its second launch's cap, LaunchOptions.rest_max_registers;
    None: the first's), "ahead" with every ``overlaps`` (LaunchOptions.overlap); ``wind``: in
    benchmarks.advance's gusty wind (names ``advance_tune_wind...``)."""
    import warp as wp

    from benchmarks.advance import run as advance
    from lightfall.simulation.types import LaunchOptions

    device = wp.get_device(device)
    if not device.is_cuda:
        return []
    rows = []
    for cap in caps:
        for fast in fast_math:
            for block in block_dims:
                for split, rest, overlap in [(s, r, k) for s in splits for r in (rest_caps if s != "none" else (None,))
                                             for k in (overlaps if s == "ahead" else (1,))]:
                    rest = None if rest is None or rest < 0 else int(rest)
                    first = None if cap < 0 else int(cap)
                    if rest is not None and rest == first:
                        continue  # the same kernels as rest None
                    options = LaunchOptions(fast_math=bool(fast), max_registers=first, block_dim=int(block),
                                            split=str(split), rest_max_registers=rest, overlap=int(overlap))
                    for fps in fps_values:
                        for grouped in grouping:
                            tag = "default" if first is None else first
                            prefix = (f"advance_tune{'_wind' if wind else ''}.r{tag}{'.fast' if fast else ''}.b{block}"
                                      f"{'' if split == 'none' else f'.split-{split}'}"
                                      f"{'' if rest is None else f'.rest-r{rest}'}"
                                      f"{'' if overlap == 1 else f'.overlap{overlap}'}"
                                      f"{'' if fps == 60.0 else f'.fps{fps:g}'}.{'grouped' if grouped else 'mixed'}")
                            for r in advance(device, n_values=n_values, frames=frames, repeat=repeat,
                                             warmup_frames=warmup_frames, fps=float(fps), options=options, wind=wind,
                                             group_bodies=bool(grouped), prefix=prefix):
                                r["name"] = f"{prefix}.{r['n']}"  # named by the variant's own tags
                                r["split"] = split
                                r["rest_max_registers"] = rest
                                r["overlap"] = int(overlap)
                                rows.append(r)
                                print(f"{r['name']}.{r['metric']} {r['value']:.4g}", file=sys.stderr, flush=True)
    return rows
