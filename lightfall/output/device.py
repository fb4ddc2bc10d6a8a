"""The writer's per-frame arrays prepared on the simulator's device (docs/design.md §12):
:class:`DeviceFrames` launches :func:`lightfall.kernels.output.stage_frame` on a state and
copies its results to host buffers (pinned on a GPU), so that the host only wraps them in Vt
arrays: no axis conversion, normalisation, half-precision rounding or extent on the host.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import warp as wp

from lightfall.kernels import output as kout


class DeviceFrames:
    """Prepares frames of ``sim`` (a :class:`lightfall.simulation.simulator.Simulator`) for the
    instancers ``instancers`` (:class:`lightfall.output.stage.Instancer`, their scales and
    prototype boxes) of a stage with ``up_axis`` and ``meters_per_unit``."""

    #: Host arrays of a prepared frame, by name (the stage's axes and units).
    FIELDS = ("position", "orientation", "orientation_h", "velocity", "angular_velocity", "flags")

    def __init__(self, sim, instancers: Sequence, up_axis: str, meters_per_unit: float):
        model, device = sim.model, sim.device
        n = model.body_count
        self.sim = sim
        self.device = device
        self.groups = len(instancers)
        self.up_y = int(up_axis == "Y")
        self.inv_mpu = float(1.0 / meters_per_unit)
        order = model.body_order if model.body_order is not None else np.arange(n)
        group = np.zeros(n, dtype=np.int32)
        centre = np.zeros((n, 3), dtype=np.float32)
        half = np.zeros((n, 3), dtype=np.float32)
        for g, r in enumerate(instancers):
            rows = slice(r.start, r.stop)
            group[rows] = g
            pc = (0.5 * (r.proto_lo + r.proto_hi)).astype(np.float32)[r.proto_indices]
            ph = (0.5 * (r.proto_hi - r.proto_lo)).astype(np.float32)[r.proto_indices]
            centre[rows] = r.scales * pc
            half[rows] = np.abs(r.scales) * ph
        self._model_inputs = [self.up_y, self.inv_mpu,
                              wp.array(np.asarray(order, dtype=np.int32), dtype=wp.int32, device=device),
                              wp.array(group, dtype=wp.int32, device=device),
                              wp.array(centre, dtype=wp.vec3, device=device),
                              wp.array(half, dtype=wp.vec3, device=device)]
        dtypes = {"position": wp.vec3, "orientation": wp.quat, "orientation_h": kout.vec4h, "velocity": wp.vec3,
                  "angular_velocity": wp.vec3, "flags": wp.int32}
        self._out = {name: wp.empty(n, dtype=dtypes[name], device=device) for name in self.FIELDS}
        # on the CPU one launch a range of slots, on the simulator's threads, each with extents of
        # its own (merged on the host): Warp's CPU launches run one thread each
        self._ranges = sim._ranges if device.is_cpu else [(0, n)]
        self._pool = sim._pool if len(self._ranges) > 1 else None
        self._lo = [wp.empty(self.groups, dtype=wp.vec3, device=device) for _ in self._ranges]
        self._hi = [wp.empty(self.groups, dtype=wp.vec3, device=device) for _ in self._ranges]
        pinned = device.is_cuda
        if device.is_cpu:  # the results are in host memory already
            self._host, self._host_lo, self._host_hi = self._out, self._lo, self._hi
        else:
            self._host = {name: wp.empty(n, dtype=dtypes[name], device="cpu", pinned=pinned) for name in self.FIELDS}
            self._host_lo = [wp.empty(self.groups, dtype=wp.vec3, device="cpu", pinned=pinned) for _ in self._lo]
            self._host_hi = [wp.empty(self.groups, dtype=wp.vec3, device="cpu", pinned=pinned) for _ in self._hi]

    def frame(self, state, copy: bool) -> dict:
        """The prepared arrays of ``state`` (a :class:`lightfall.simulation.types.State` of the simulator's
        model) on the host, bodies in the order given to build_model: :attr:`FIELDS` and
        ``extent`` (groups, 2, 3) float32 (lo, hi per instancer, all instances drawn); views of
        buffers the next call overwrites unless ``copy``."""
        big = float(np.finfo(np.float32).max)
        for lo, hi in zip(self._lo, self._hi):
            lo.fill_(wp.vec3(big, big, big))
            hi.fill_(wp.vec3(-big, -big, -big))
        up_y, inv_mpu, index, *per_body = self._model_inputs
        fields = (state.position, state.orientation, state.velocity, state.angular_velocity, state.flags)

        def launch(r):
            a, b = self._ranges[r]
            wp.launch(kout.stage_frame, dim=b - a, device=self.device,
                      inputs=[up_y, inv_mpu, index[a:b], *per_body, *(f[a:b] for f in fields)],
                      outputs=[*self._out.values(), self._lo[r], self._hi[r]])

        if self._pool is None:
            launch(0)
        else:
            for f in [self._pool.submit(launch, r) for r in range(len(self._ranges))]:
                f.result()
        if self._host is not self._out:
            for name, a in self._out.items():
                wp.copy(self._host[name], a)
            for r in range(len(self._ranges)):
                wp.copy(self._host_lo[r], self._lo[r])
                wp.copy(self._host_hi[r], self._hi[r])
        wp.synchronize_device(self.device)
        out = {name: a.numpy() for name, a in self._host.items()}
        out["orientation_h"] = out["orientation_h"].view(np.float16).reshape(-1, 4)
        out["extent"] = np.stack([np.min([h.numpy() for h in self._host_lo], axis=0),
                                  np.max([h.numpy() for h in self._host_hi], axis=0)], axis=1)
        return {name: a.copy() for name, a in out.items()} if copy else out
