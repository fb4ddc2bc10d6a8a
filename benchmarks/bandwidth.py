"""The device's copy bandwidth, measured the way the roofline counts it (bytes read + written):
a trivial kernel reading one vec4 and writing one vec4 per item (32 bytes an item)."""

from __future__ import annotations

import time

import warp as wp


@wp.kernel
def _copy_vec4(src: wp.array(dtype=wp.vec4), dst: wp.array(dtype=wp.vec4)):
    i = wp.tid()
    dst[i] = src[i]


def run(device="cpu", items: int | None = None, repeat: int = 10) -> list[dict]:
    device = wp.get_device(device)
    items = items or (64 << 20 if device.is_cuda else 8 << 20)
    src = wp.ones(items, dtype=wp.vec4, device=device)
    dst = wp.zeros(items, dtype=wp.vec4, device=device)
    wp.launch(_copy_vec4, dim=items, inputs=[src, dst], device=device)
    wp.synchronize_device(device)
    rates = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        wp.launch(_copy_vec4, dim=items, inputs=[src, dst], device=device)
        wp.synchronize_device(device)
        rates.append(items * 32 / (time.perf_counter() - t0))
    rates.sort()
    return [{"name": "copy_bandwidth", "metric": "bytes_per_s", "value": rates[len(rates) // 2], "min": rates[0],
             "median": rates[len(rates) // 2], "max": rates[-1], "items": items}]
