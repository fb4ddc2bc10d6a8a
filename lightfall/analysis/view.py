"""``lightfall view``: a scene simulated live, or a written file played back, in the browser.

The page is served by viser (a maintained Python library for 3D scenes in a web page, over a
websocket; docs/design.md §16 says why): the bodies are its batched meshes, one per prototype
of an emitter, each instance at its body's position, orientation and (length, chord,
thickness) scale, in the frame the simulator uses (z up, metres). The live view is a frame
sink (:class:`ViewSink`) of the one pipeline of every run (:func:`lightfall.output.run.simulate`):
the frames it shows are those ``lightfall run`` writes for the same scene and seed. A control
that changes the scene (wind, count scale, seed) ends the pipeline after the current frame and
starts it again from the scene's first frame; a change of the wind's speed or direction keeps
the bodies and the wind's synthesised turbulence, rescaled and rotated
(:func:`lightfall.shot.wind.restyle_matrix`), so that it shows within a frame or two.
"""

from __future__ import annotations

import contextlib
import functools
import io
import socket
import threading
import time
import webbrowser
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser
from pxr import Sdf, Tf, Usd, UsdGeom

from lightfall.analysis.preview import LANDED_COLOUR, MOTION_COLOURS
from lightfall.analysis.reader import USD_SUFFIXES, read_tracks
from lightfall.errors import LightfallError
from lightfall.output.run import simulate
from lightfall.output.sinks import FrameSink
from lightfall.physics.database import load_database
from lightfall.scene.prototypes import AssetPrototype, builtin_prototype, emitter_prototypes
from lightfall.scene.schema import load_scene, scaled
from lightfall.shot.wind import Wind, synthesize
from lightfall.signals import Interrupted
from lightfall.simulation.build import scene_bodies, scene_wind_settings

#: How the bodies are coloured: their own colour, the main regime of each (phase diagram,
#: Fig. 3) or their current primitive motion (the Markov chain's state).
COLOUR_MODES = ("body", "regime", "motion")
#: Wind arrows drawn (a square grid at the bodies' mean release height) and how often (frames).
WIND_ARROWS, WIND_ARROW_EVERY = 8, 6
#: The controls whose change keeps the bodies (the population): the wind's; its field is transformed.
WIND_CONTROLS = frozenset({"wind_speed", "wind_direction"})
#: Seconds of a still-air scene shown (no restart meanwhile) before the wind its speed control
#: would switch on is synthesised in the background (a seed's restarts do not wait for it).
WIND_PREPARE_AFTER_S = 2.0
#: Seconds the wind arrows stand for: an arrow is the distance the wind carries air in that time (m).
WIND_ARROW_SECONDS = 0.25


def _rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)], dtype=np.uint8)


#: Colour of each primitive motion / regime 1..6 (index 0: landed or unknown), as preview draws them.
STATE_RGB = np.stack([_rgb(LANDED_COLOUR)] + [_rgb(MOTION_COLOURS[k]) for k in range(1, 7)])


def check_port(host: str, port: int) -> None:
    """Refuse a port already in use on ``host`` (viser itself would take the next free one, and
    the page would not be where the first printed line says) and a host this machine cannot
    listen on."""
    if not 0 <= port <= 65535:
        raise LightfallError(f"--port: {port} is not a port; allowed: 0 (any free port) .. 65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise LightfallError(f"--host: {host!r} is not an address of this machine ({e.strerror})") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind(address)
        except OSError as e:
            if e.errno in (98, 48, 10048):  # EADDRINUSE (Linux, macOS, Windows)
                raise LightfallError(f"--port: {port} is already in use on {host}; choose another (0: any free "
                                     "port)") from None
            raise LightfallError(f"--host: cannot listen on {host}:{port} ({e.strerror or e})") from None


class Page:
    """The viser server and what every view draws: bodies as batched meshes, the ground,
    terrain and colliders, the frame rate. Listens on ``host`` only (never on every interface
    unless asked for 0.0.0.0)."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8080):
        check_port(host, port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: the URL line is ours
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        bound = self.server.get_port()
        if port and bound != port:  # taken between the check and viser's bind
            self.stop()
            raise LightfallError(f"--port: {port} is already in use on {host}; choose another (0: any free port)")
        self.host, self.port = host, bound
        self.server.scene.set_up_direction("+z")
        self.bodies: list = []  # [(batched mesh handle, rows, vertices, triangles)]
        self.status = self.server.gui.add_markdown("starting")

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def stop(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints "Server stopped"
            self.server.stop()

    def set_bodies(self, groups, positions, orientations, scales, colours) -> None:
        """One batched mesh a group: ``groups`` [(vertices (V, 3), triangles (T, 3), rows)]; the
        arrays (N, ...) hold every body (positions m, orientations xyzw, scales m, colours uint8)."""
        same = len(groups) == len(self.bodies) and all(
            len(rows) == len(r) and np.array_equal(vertices, v) and np.array_equal(tri, t)
            for (vertices, tri, rows), (_, r, v, t) in zip(groups, self.bodies))
        if same:  # the same meshes and counts (a new seed or wind): the instances' new values only
            self.bodies = [(h, rows, v, t) for (h, _, v, t), (_, _, rows) in zip(self.bodies, groups)]
            self.move(positions, orientations, scales, colours)
            return
        for handle, *_ in self.bodies:
            handle.remove()
        self.bodies = []
        for k, (vertices, tri, rows) in enumerate(groups):
            handle = self.server.scene.add_batched_meshes_simple(
                f"/bodies/{k}", vertices, tri, batched_wxyzs=orientations[rows][:, [3, 0, 1, 2]],
                batched_positions=positions[rows], batched_scales=scales[rows], batched_colors=colours[rows],
                side="double", lod="off", cast_shadow=False, receive_shadow=False)
            self.bodies.append((handle, rows, vertices, tri))

    def move(self, positions, orientations, scales=None, colours=None) -> None:
        """Every body to its new pose (and scale, colour where given), in one atomic update."""
        wxyz = orientations[:, [3, 0, 1, 2]]
        with self.server.atomic():
            for handle, rows, *_ in self.bodies:
                handle.batched_positions = positions[rows]
                handle.batched_wxyzs = wxyz[rows]
                if scales is not None:
                    handle.batched_scales = scales[rows]
                if colours is not None:
                    handle.batched_colors = colours[rows]

    def set_surfaces(self, scene=None, *, ground: float = 0.0, extent: float = 10.0) -> None:
        """The ground plane (a grid at ``ground`` m) or the scene's terrain, and its colliders."""
        table = getattr(scene, "table", None)
        terrain = getattr(table, "ground", None)
        colliders = list(getattr(scene, "colliders", []) or [])
        if terrain is None:
            self.server.scene.add_grid("/ground", width=2 * extent, height=2 * extent, cell_size=max(extent / 10, 0.1),
                                       position=(0.0, 0.0, ground), plane_opacity=0.25, plane_color=(170, 190, 150))
        else:
            self.server.scene.add_mesh_simple("/terrain", np.asarray(terrain.vertices, dtype=np.float32),
                                              np.asarray(terrain.triangles, dtype=np.uint32), color=(150, 140, 110),
                                              side="double")
        for k, c in enumerate(colliders):
            self.server.scene.add_mesh_simple(f"/colliders/{k}", np.asarray(c.vertices, dtype=np.float32),
                                              np.asarray(c.triangles, dtype=np.uint32), color=(120, 130, 160),
                                              opacity=0.8, side="double")

    def look_at(self, centre, radius: float) -> None:
        cam = self.server.initial_camera
        cam.look_at = tuple(float(x) for x in centre)
        cam.position = tuple(float(x) for x in np.asarray(centre) + radius * np.array([1.1, -1.1, 0.45]))


def triangles(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Faces given as vertex counts and concatenated indices, as triangles (a fan from each
    face's first vertex; lightfall's prototypes are triangulated already)."""
    out, at = [], 0
    for n in np.asarray(counts, dtype=np.int64):
        face = indices[at:at + n]
        out.extend((face[0], face[j], face[j + 1]) for j in range(1, n - 1))
        at += n
    return np.asarray(out, dtype=np.uint32).reshape(-1, 3)


def prim_meshes(root, frame) -> tuple[np.ndarray, np.ndarray] | None:
    """Every ``UsdGeom.Mesh`` at or under the prim ``root`` (instance proxies included) as one
    (vertices, triangles), the vertices mapped by ``frame(mesh)`` (the mesh's 4 x 4 row-vector
    transform to the space wanted) at the earliest time code; None where there is no face."""
    at = Usd.TimeCode.EarliestTime()
    verts, tris, base = [], [], 0
    for prim in Usd.PrimRange(root, Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        m = UsdGeom.Mesh(prim)
        points, counts, indices = (m.GetPointsAttr().Get(at), m.GetFaceVertexCountsAttr().Get(at),
                                   m.GetFaceVertexIndicesAttr().Get(at))
        if not points or not counts or not indices:
            continue
        v = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        t = triangles(np.asarray(counts), np.asarray(indices))
        if len(t) == 0 or t.max() >= len(v):
            continue
        xf = frame(prim)
        verts.append(v @ xf[:3, :3] + xf[3, :3])
        tris.append(t + base)
        base += len(v)
    if not tris:
        return None
    return np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.uint32)


@functools.lru_cache(maxsize=64)
def _asset_geometry(asset: str, prim: str | None, scale: tuple, mtime_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        stage = Usd.Stage.Open(asset, Usd.Stage.LoadAll)
    except Tf.ErrorException:
        return None
    root = stage.GetPrimAtPath(prim) if prim else stage.GetDefaultPrim()
    if not root or not root.IsValid():
        return None
    cache = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    # the output's prototype prim references ``root`` and appends its scale op to root's own
    # transform: a point p of a mesh goes to ((p M_mesh->root) * scale) M_root (row vectors)
    local = (np.array(cache.GetLocalTransformation(root)[0], dtype=np.float64) if root.IsA(UsdGeom.Xformable)
             else np.eye(4))

    def frame(mesh):
        rel = np.array(cache.ComputeRelativeTransform(mesh, root)[0], dtype=np.float64) if mesh != root else np.eye(4)
        return rel @ np.diag([*scale, 1.0]) @ local

    return prim_meshes(root, frame)


def proto_geometry(proto) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a prototype in the body frame, as the output draws it before
    each instance's scale: a built-in or mesh prototype at unit size; a referenced USD asset's
    meshes (every mesh under its prim, in the prim's parent space, the asset's own units, its
    scale applied: an asset modelled at unit size, or a source instancer's prototype whose
    instance scale takes it to metres). An asset that has no mesh to read: the unit rectangle."""
    if isinstance(proto, AssetPrototype):
        path = Path(proto.asset)
        try:
            mtime = path.stat().st_mtime_ns
        except OSError:
            mtime = -1
        mesh = _asset_geometry(str(path), proto.prim, tuple(float(x) for x in proto.scale), mtime)
        if mesh is not None:
            return mesh
        proto = builtin_prototype("rectangle")
    return (np.asarray(proto.points, dtype=np.float32),
            triangles(proto.face_vertex_counts, proto.face_vertex_indices))


def scene_groups(scene, population) -> list:
    """[(vertices, triangles, rows)]: the bodies of each prototype of each emitter."""
    groups = []
    for k, e in enumerate(scene.emitters):
        rows = np.asarray(population.rows(k))
        for p, proto in enumerate(emitter_prototypes(e)):
            mine = rows[population.proto_index[rows] == p]
            if len(mine):
                groups.append((*proto_geometry(proto), mine))
    return groups


@dataclass
class Controls:
    """What the page's controls ask for: scene changes (restart the simulation) and playback."""

    seed: int
    count_scale: float
    wind_speed: float
    wind_direction: float
    colour: str = "body"
    playing: bool = True
    steps: int = 0
    #: Set when a control that changes the scene moved (time.perf_counter() of the change).
    restart_at: float | None = None
    #: The controls moved since the last restart ("restart": the button).
    changed: set = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


class ViewSink(FrameSink):
    """The live view as a frame sink: sends each frame's poses to the page, at the scene's frame
    rate when the simulator keeps up (never faster), waits while paused, and is ``done`` when a
    control asks for a restart or the view's time is up."""

    def __init__(self, view: "LiveView"):
        self.view = view
        self.frames = 0
        self.last_code = None

    def begin(self, scene, population, device) -> None:
        v = self.view
        self.scene, self.population = scene, population
        self.fps = float(scene.fps)
        self.t_begin, self.prepared = time.perf_counter(), False  # (wall time: the still air's wind, later)
        same = v.sink_regime is not None and v.sink_regime[0] is population
        self.regime = v.sink_regime[1] if same else scene_bodies(scene, population).regime
        v.sink_regime = (population, self.regime)
        self.colour = np.clip(np.asarray(population.color) * 255.0, 0, 255).astype(np.uint8)
        self.scale = np.asarray(population.scales, dtype=np.float32)
        self.wait = np.isin(population.emitter, [k for k, e in enumerate(scene.emitters)
                                                 if e.before_release == "wait"])
        self.shown = None
        self.mode = None
        v.set_stage(scene, population)
        q = np.tile(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32), (population.count, 1))
        v.page.set_bodies(scene_groups(scene, population), np.asarray(population.position, dtype=np.float32), q,
                          np.zeros_like(self.scale), self.colour)

    def attach(self, sim) -> None:
        self.sim = sim
        self.wind = sim.wind
        self.t0 = None

    def _colours(self, motion: np.ndarray, landed: np.ndarray) -> np.ndarray | None:
        mode = self.view.controls.colour
        if mode == "motion":
            return STATE_RGB[np.where(landed, 0, motion)]
        if mode == self.mode:
            return None
        self.mode = mode
        return STATE_RGB[self.regime] if mode == "regime" else self.colour

    def take(self, code: int, sim) -> None:
        v = self.view
        if not v.wait_to_play(self):
            return
        f = sim.frame_to_host()
        shown = f.released | self.wait
        scales = None
        if self.shown is None or not np.array_equal(shown, self.shown):
            self.shown = shown.copy()
            scales = np.where(shown[:, None], self.scale, 0.0).astype(np.float32)
        v.page.move(f.position, f.orientation, scales, self._colours(f.motion, f.landed))
        self.last_code = code
        if self.wind is not None and self.frames % WIND_ARROW_EVERY == 0:
            v.draw_wind(self.wind)
        self.frames += 1
        if self.wind is None and not self.prepared and time.perf_counter() - self.t_begin >= WIND_PREPARE_AFTER_S:
            self.prepared = True
            v._prepare_wind()
        v.shown_frame(self, code)

    def close(self) -> dict:
        return {"frames": self.frames}


class LiveView:
    """``lightfall view SCENE.toml``: the scene simulated and shown until ``duration`` s (None:
    until interrupted), restarted from its first frame at its end and when a control changes
    the scene."""

    def __init__(self, scene_file, page: Page, *, device="cpu", count_scale: float = 1.0, duration: float | None = None,
                 overrides: dict | None = None):
        self.scene_file, self.page, self.device, self.duration = Path(scene_file), page, device, duration
        self.overrides = dict(overrides or {})
        scene = self.load_scene(count_scale=count_scale)
        wind = scene.wind
        self.has_wind = wind is not None
        self.controls = Controls(seed=int(scene.seed), count_scale=float(count_scale),
                                 wind_speed=float(wind.speed) if wind is not None else 0.0,
                                 wind_direction=float(wind.direction) if wind is not None else 0.0)
        self.frames = 0
        self._staged = False
        self.latencies: list[float] = []
        self._first_frame, self._pending, self._window, self._status_at = None, None, [], 0.0
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._deadline = None
        self._wind_arrows = None
        #: The last wind shown that blew: a wind speed or direction change transforms its field
        #: (lightfall.shot.wind.Wind's ``like``).
        self._wind = None
        self.sink = None
        #: (population, its main regimes) of the last scene begun: reused by a wind change.
        self.sink_regime = None
        #: In still air: (settings, future synthesis) of the wind the speed control switches on.
        self._prepared: tuple | None = None
        self.database = load_database()  # once: a restart builds only the bodies and the simulator
        self._gui()

    def load_scene(self, *, count_scale: float | None = None):
        """The scene with the controls' seed, wind and count scale."""
        c = getattr(self, "controls", None)
        over = dict(self.overrides)
        if c is not None:
            over["scene.seed"] = c.seed
            if c.wind_speed > 0 or self.has_wind:  # (0 on a scene with wind: still air)
                over.update({"wind.speed": c.wind_speed, "wind.direction": c.wind_direction})
            count_scale = c.count_scale
        scene = load_scene(self.scene_file, over or None)
        return scaled(scene, count_scale) if count_scale != 1.0 else scene

    def _prepare_wind(self) -> None:
        """In still air, the wind the speed control would switch on, at 1 m/s (its speed and
        direction are then the control's: lightfall.shot.wind.restyle_matrix), synthesised on a
        background thread while the view runs, once for each seed (``_prepared``)."""
        if self._wind is not None:  # a wind shown before: the control transforms that one
            return
        try:
            settings = scene_wind_settings(load_scene(self.scene_file, {
                **self.overrides, "scene.seed": self.controls.seed, "wind.speed": 1.0, "wind.direction": 0.0}))
        except LightfallError:  # a wind this scene refuses: the control says so when moved
            settings = None
        if settings is None or (self._prepared is not None and self._prepared[0] == settings):
            return
        pool = ThreadPoolExecutor(1, thread_name_prefix="lightfall-view-wind")
        self._prepared = (settings, pool.submit(synthesize, settings))
        pool.shutdown(wait=False)

    def _gui(self) -> None:
        gui, c = self.page.server.gui, self.controls
        buttons = gui.add_button_group("playback", ("pause", "play", "step", "restart"))
        speed = gui.add_slider("wind speed (m/s)", 0.0, max(20.0, c.wind_speed), 0.5, c.wind_speed)
        direction = gui.add_slider("wind direction (deg)", -360.0, 360.0, 5.0, c.wind_direction)
        scale = gui.add_slider("count scale", min(0.01, c.count_scale), max(10.0, c.count_scale), 0.01, c.count_scale)
        seed = gui.add_number("seed", c.seed, min=0, step=1)
        colour = gui.add_dropdown("colour by", COLOUR_MODES, initial_value=c.colour)
        self.handles = dict(buttons=buttons, speed=speed, direction=direction, scale=scale, seed=seed, colour=colour)

        @buttons.on_click
        def _(event) -> None:
            self.press(event.target.value)

        for key, handle in (("wind_speed", speed), ("wind_direction", direction), ("count_scale", scale),
                            ("seed", seed)):
            handle.on_update(lambda event, key=key: self.change(**{key: event.target.value}))
        colour.on_update(lambda event: self.change(colour=event.target.value))

    def press(self, button: str) -> None:
        """A playback button: pause, play, step (one frame, paused) or restart."""
        c = self.controls
        with c.lock:
            if button == "pause":
                c.playing = False
            elif button == "play":
                c.playing = True
            elif button == "step":
                c.playing, c.steps = False, c.steps + 1
            elif button == "restart":
                c.restart_at = time.perf_counter()
                c.changed.add("restart")
        self._wake.set()

    def change(self, **values) -> None:
        """Controls moved: the colour applies at the next frame; the others restart the scene."""
        c = self.controls
        with c.lock:
            for k, x in values.items():
                setattr(c, k, int(x) if k == "seed" else x)
            if set(values) - {"colour"}:
                c.restart_at = time.perf_counter()
                c.changed |= set(values) - {"colour"}
        self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def _over(self) -> bool:
        if self._deadline is not None and time.perf_counter() >= self._deadline:
            self._stop.set()
        return self._stop.is_set()

    def wait_to_play(self, sink: ViewSink) -> bool:
        """Before a frame is shown: pace to the scene's fps, wait while paused; False (and the
        sink done) when the view restarts or stops."""
        c = self.controls
        while True:
            if self._over() or c.restart_at is not None:
                sink.done = True
                return False
            with c.lock:
                go = c.playing or c.steps > 0
                if go and not c.playing:
                    c.steps -= 1
            if go:
                break
            sink.t0 = None  # paused: the clock starts again on play
            self._wake.wait(0.05)
            self._wake.clear()
        now = time.perf_counter()
        if sink.t0 is None:
            sink.t0, sink.n0 = now, sink.frames
        due = sink.t0 + (sink.frames - sink.n0) / sink.fps
        while due > now:  # (a control's change wakes it: a restart does not wait for the frame's time)
            self._wake.wait(due - now)
            self._wake.clear()
            if self._over() or c.restart_at is not None:
                sink.done = True
                return False
            now = time.perf_counter()
        return True

    def shown_frame(self, sink: ViewSink, code: int) -> None:
        now = time.perf_counter()
        if self._first_frame is None:
            self._first_frame = now
        if self._pending is not None:  # the first frame of a restart: the control's change is on screen
            self.latencies.append(now - self._pending)
            self._pending = None
        self.frames += 1
        self._window.append(now)
        while self._window and now - self._window[0] > 1.0:
            self._window.pop(0)
        if now - self._status_at > 0.25:
            self._status_at = now
            rate = (len(self._window) - 1) / max(now - self._window[0], 1e-9) if len(self._window) > 1 else 0.0
            self.page.status.content = (f"**{rate:.1f} frames/s** (scene {sink.fps:g}) · frame {code} of "
                                        f"{sink.scene.start_frame}..{sink.scene.end_frame} · {sink.population.count} "
                                        "bodies")

    def draw_wind(self, wind) -> None:
        """Arrows of the wind over the bodies' release area, at their mean release height."""
        p = np.asarray(self.sink.population.position)
        lo, hi = p[:, :2].min(axis=0) - 1.0, p[:, :2].max(axis=0) + 1.0
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], WIND_ARROWS), np.linspace(lo[1], hi[1], WIND_ARROWS))
        pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(np.mean(p[:, 2])))])
        u = wind.sample(pts)
        seg = np.stack([pts, pts + WIND_ARROW_SECONDS * u], axis=1).astype(np.float32)
        if self._wind_arrows is None:
            self._wind_arrows = self.page.server.scene.add_arrows("/wind", seg, (70, 130, 230), shaft_radius=0.01,
                                                                  head_radius=0.03, head_length=0.06)
        else:
            self._wind_arrows.points = seg

    def run(self) -> dict:
        """Show the scene until the duration is up or the view is interrupted; the summary:
        bodies (of the last scene shown), frames shown and frames/s from the first frame shown
        to the end (wall time)."""
        t_start = time.perf_counter()
        self._deadline = None if self.duration is None else t_start + self.duration
        self._first_frame, self._pending, self._window, self._status_at = None, None, [], 0.0
        self.frames, self.latencies = 0, []
        self._stop.clear()
        try:
            while not self._over():
                c = self.controls
                with c.lock:
                    self._pending, c.restart_at = c.restart_at, None
                    changed, c.changed = c.changed, set()
                try:
                    scene = self.load_scene()
                except LightfallError as e:  # a control's value the scene refuses: said on the page
                    self.page.status.content = f"**cannot restart:** {e}"
                    while not self._over() and c.restart_at is None:
                        self._wake.wait(0.1)
                        self._wake.clear()
                    continue
                if self._wind_arrows is not None and scene.wind is None:
                    self._wind_arrows.remove()
                    self._wind_arrows = None
                if scene.wind is not None and self._wind is None and self._prepared is not None:
                    settings, synthesis = self._prepared
                    self._prepared = None
                    self._wind = Wind(settings, self.device, synthesis=synthesis.result())
                last = getattr(self.sink, "population", None)  # a change of the wind alone: the same bodies
                same_bodies = last is not None and changed and changed <= WIND_CONTROLS
                self.sink = ViewSink(self)
                simulate(scene, [self.sink], device=self.device, database=self.database, wind_like=self._wind,
                         population=last if same_bodies else None)
                shown = getattr(self.sink, "wind", None)
                if shown is not None and shown.settings.speed > 0:  # (still air has no field to transform)
                    self._wind = shown
        except (Interrupted, KeyboardInterrupt):  # Ctrl-C ends a live view: the summary still comes
            pass
        pop = getattr(self.sink, "population", None)
        span = (time.perf_counter() - self._first_frame) if self._first_frame is not None else 0.0
        return {"bodies": 0 if pop is None else int(pop.count), "frames": self.frames,
                "frames_per_s": self.frames / span if span > 0 else 0.0, "restart_latency_s": list(self.latencies)}

    def set_stage(self, scene, population) -> None:
        """The ground (or terrain), the colliders and the camera, once: around the bodies' release positions."""
        if self._staged:
            return
        self._staged = True
        p = np.asarray(population.position, dtype=np.float64)
        centre = p.mean(axis=0)
        radius = max(2.0, float(np.max(np.ptp(p, axis=0))), float(centre[2] - scene.ground_height))
        self.page.set_surfaces(scene, ground=scene.ground_height, extent=max(5.0, 1.5 * radius))
        self.page.look_at((centre[0], centre[1], 0.5 * (centre[2] + scene.ground_height)), radius)


def check_lightfall_output(path: Path) -> None:
    """Refuse a file that is not USD, or USD that lightfall did not write (its root layer has no
    ``lightfall:version``)."""
    if not path.is_file():
        raise LightfallError(f"view: {str(path)!r} is not a file; a scene .toml or a .usdc/.usda written by "
                             "lightfall run is required")
    if path.suffix.lower() not in USD_SUFFIXES:
        raise LightfallError(f"view: {str(path)!r} must be a scene .toml or a {'/'.join(USD_SUFFIXES)} file "
                             "written by lightfall run")
    try:
        layer = Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException:
        layer = None
    if layer is None:
        raise LightfallError(f"view: {str(path)!r} could not be opened as USD")
    if "lightfall:version" not in (layer.customLayerData or {}):
        raise LightfallError(f"view: {str(path)!r} is not a lightfall output (no lightfall:version in its layer "
                             "metadata); give a file written by lightfall run or assemble")


def instancer_meshes(path: Path) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """For each PointInstancer of the stage (in read_tracks' order), each prototype's meshes
    as (vertices, triangles), in the prototype root's parent space and stage units (a prototype
    without a mesh: the unit rectangle), and each instancer's displayColor per instance (uint8,
    or None)."""
    stage = Usd.Stage.Open(str(path))
    cache = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    out = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        inst = UsdGeom.PointInstancer(prim)
        meshes = []
        for target in inst.GetPrototypesRel().GetTargets():
            root = stage.GetPrimAtPath(target)
            mesh = prim_meshes(root, lambda m, parent=root.GetParent(): np.array(
                cache.ComputeRelativeTransform(m, parent)[0], dtype=np.float64))
            meshes.append(mesh if mesh is not None else proto_geometry(builtin_prototype("rectangle")))
        colour = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        rgb = np.asarray(colour.Get(), dtype=np.float64).reshape(-1, 3) if colour and colour.HasAuthoredValue() else None
        out.append((meshes, None if rgb is None else np.clip(rgb * 255.0, 0, 255).astype(np.uint8)))
    return out


class Playback:
    """``lightfall view OUT.usdc``: a written file played back at its time codes per second,
    with a time slider over its frames (read at whole time codes: a file with motion samples
    across the shutter plays its frames)."""

    def __init__(self, path, page: Page, *, duration: float | None = None):
        path = Path(path)
        check_lightfall_output(path)
        tracks, info = read_tracks(path, who="view")
        self.page, self.duration = page, duration
        self.fps = float(info.time_codes_per_second)
        self.codes = info.time_codes
        frames = min(len(t.times) for t in tracks)
        self.count = sum(t.position.shape[1] for t in tracks)
        meshes = instancer_meshes(path)
        groups, pos, quat, scale, colour, vis, at = [], [], [], [], [], [], 0
        for t, (protos, rgb) in zip(tracks, meshes):
            n = t.position.shape[1]
            for p, (vertices, tri) in enumerate(protos):
                rows = at + np.flatnonzero(t.proto_index == p)
                if len(rows):
                    groups.append((vertices, tri, rows))
            pos.append(t.position[:frames])
            quat.append(t.orientation[:frames])
            scale.append(t.scale)  # (m): unit-size prototypes times the instance scale
            colour.append(rgb if rgb is not None and len(rgb) == n else np.full((n, 3), 180, dtype=np.uint8))
            vis.append(t.visible[:frames])
            at += n
        self.position = np.concatenate(pos, axis=1).astype(np.float32)
        self.orientation = np.concatenate(quat, axis=1).astype(np.float32)
        self.scale = np.concatenate(scale).astype(np.float32)
        self.visible = np.concatenate(vis, axis=1)
        self.frames = frames
        ground = info.ground if info.ground is not None else float(self.position[..., 2].min())
        page.set_bodies(groups, self.position[0], self.orientation[0], self._scales(0), np.concatenate(colour))
        page.set_surfaces(ground=ground, extent=max(10.0, float(np.ptp(self.position[..., :2]))))
        p0 = self.position[0]
        page.look_at((*p0[:, :2].mean(axis=0), 0.5 * (p0[:, 2].mean() + ground)),
                     max(2.0, float(np.ptp(p0, axis=0).max()), float(p0[:, 2].mean() - ground)))
        gui = page.server.gui
        self.slider = gui.add_slider("frame", 0, frames - 1, 1, 0)
        self.buttons = gui.add_button_group("playback", ("pause", "play", "step", "restart"))
        self.playing, self.frame, self._wake = True, 0, threading.Event()

        @self.buttons.on_click
        def _(event) -> None:
            b = event.target.value
            self.playing = b == "play"
            if b == "step":
                self._seek((self.frame + 1) % self.frames)
            elif b == "restart":
                self._seek(0)
                self.playing = True
            self._wake.set()

        @self.slider.on_update
        def _(event) -> None:
            if int(event.target.value) != self.frame:
                self._seek(int(event.target.value))

    def _scales(self, k: int) -> np.ndarray:
        return np.where(self.visible[k][:, None], self.scale, 0.0).astype(np.float32)

    def _seek(self, k: int) -> None:
        self.frame = k
        self.page.move(self.position[k], self.orientation[k], self._scales(k))
        if int(self.slider.value) != k:
            self.slider.value = k

    def run(self) -> dict:
        """Play until the duration is up or interrupted; the summary as the live view's."""
        t0 = time.perf_counter()
        end = None if self.duration is None else t0 + self.duration
        shown = 0
        due = t0
        try:
            while end is None or time.perf_counter() < end:
                if not self.playing:
                    self._wake.wait(0.05)
                    self._wake.clear()
                    due = time.perf_counter()
                    continue
                self._seek((self.frame + 1) % self.frames if shown else self.frame)
                shown += 1
                due += 1.0 / self.fps
                now = time.perf_counter()
                if shown % 6 == 0:
                    self.page.status.content = (f"**playback** {self.fps:g} frames/s · frame {self.frame} (time code "
                                                f"{self.codes[self.frame]:g}) · {self.count} bodies")
                if due > now:
                    time.sleep(min(due - now, (end - now) if end is not None else due - now))
        except KeyboardInterrupt:
            pass
        span = time.perf_counter() - t0
        return {"bodies": self.count, "frames": shown, "frames_per_s": shown / span if span > 0 else 0.0}


def open_browser(url: str) -> None:
    """Open the page in the user's browser (in the background: a browser that takes its time
    does not hold the simulation)."""
    threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()
