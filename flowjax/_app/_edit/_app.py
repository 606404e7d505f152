"""The browser editor: a viser server that shows a scene in 3D and edits it.

The flow design workflow of Gates (1994), section 5.2, in a web page: flow primitives,
spline control points, turbulent sources, emitters and target regions are gizmos to drag;
strengths, radii, blending weights and the quadrature order are sliders and fields; the
flow is inspected with particle traces from a movable disc and an arrow grid on a movable
plane (sections 5.1.1, 5.1.2) and with the emitters' particles, played, paused and
scrubbed; and a button fits the flow to the scene's targets with [`flowjax.fit`][].

All edits go through a [`SceneModel`][flowjax._app._edit._model.SceneModel], so each one is
checked as `flowjax check` checks a file, and can be undone. Only the editor's own page
may use the server (see [`Editor`][flowjax.Editor] and `_guard.py`).
"""

import collections
import contextlib
import html
import io
import math
import secrets
import sys
import threading
import time
import traceback
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._fitting import FitOutcome, FitProgress, FitWorker
from ._guard import (
    WILDCARD,
    Gate,
    install_gate,
    page_value,
    page_vector,
    screen_gui_updates,
    show_value,
)
from ._model import NEW_KINDS, EditError, SceneModel, new_emitter, new_primitive
from ._preview import Preview, scene_extent

_COLORS = {
    "particles": (60, 130, 230),
    "traces": (20, 160, 90),
    "arrows": (230, 120, 20),
    "paths": (200, 40, 160),
    "target": (240, 170, 0),
    "reach": (40, 180, 60),
    "avoid": (220, 40, 40),
    "spline": (30, 30, 30),
    "mesh": (150, 150, 160),
}
_SLIDERS = ("strength", "radius", "core_radius", "axial_extent", "rate", "lifetime", "a", "b", "c")


class _Jobs:
    """One worker thread that runs the editor's jobs in order; a job submitted again
    under the same key before it ran replaces the waiting one (so a burst of drag
    updates costs one preview update, with the latest value)."""

    def __init__(self, on_error: Callable[[BaseException], None]):
        self._pending: collections.OrderedDict[Any, Callable[[], None]] = collections.OrderedDict()
        self._cv = threading.Condition()
        self._stop = False
        self._busy = False
        self._on_error = on_error
        self._thread = threading.Thread(target=self._loop, name="flowjax-edit", daemon=True)
        self._thread.start()

    def submit(self, key: Any, fn: Callable[[], None]) -> None:
        with self._cv:
            if key is None:
                key = object()
            self._pending[key] = fn
            self._cv.notify_all()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while self._pending or self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._pending.clear()
            self._cv.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=30)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                _, fn = self._pending.popitem(last=False)
                self._busy = True
            try:
                fn()
            except BaseException as e:  # reported in the page; the editor carries on
                self._on_error(e)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()


def _gizmo_name(path: tuple) -> str:
    return "/gizmos/" + "/".join(str(k) for k in path)


class Editor:
    """An interactive editor for a scene file, served to a web browser with viser.

    **Arguments:**

    - `scene`: the scene file (`.toml`) to edit.
    - `host`: the address to serve on: `"127.0.0.1"` (the default) keeps the editor to
      this machine; `"0.0.0.0"` serves every network interface.
    - `port`: the port; `0` (the default) picks a free one. See `Editor.url`.
    - `save_to`: where Save writes (default: the scene file itself).
    - `capacity`: the most emitted particles in the preview at once.
    - `verbose`: let viser print its own messages.
    - `token`: require the session's secret token (the default): `editor.url` carries
      it, and a request without it is refused. `False` drops it (`flowjax edit
      --no-token`): then any program on this machine (or, with another `host`, on the
      network) that can reach the port can edit and save the scene.

    Open `editor.url` in a browser, or `editor.show()` in a Jupyter notebook. Stop the
    server with `editor.stop()` (or use the editor as a context manager).

    Only the editor's own page may use it: the server refuses (`403 Forbidden`) a
    request for the page or its websocket whose `Host` is not one of the editor's own
    (`localhost`, `127.0.0.1`, `[::1]`, or `host`, with the port), whose `Origin` is
    another site's, or that lacks the token. So another web page open in the browser
    can neither drive the editor nor reach it through a name of its own (DNS
    rebinding).

    ```python
    with flowjax.Editor(flowjax.example_scene("hose")) as editor:
        print(editor.url)
        editor.wait()  # until Ctrl-C
    ```
    """

    def __init__(
        self,
        scene: str | Path,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        save_to: str | Path | None = None,
        capacity: int = 10_000,
        verbose: bool = False,
        token: bool = True,
    ):
        import viser

        self.model = SceneModel.from_file(scene)
        self.save_path = Path(scene) if save_to is None else Path(save_to)
        self.preview = Preview(self.model.scene, capacity=capacity)
        self.playing = False
        self.show_particles = True
        self.show_traces = True
        self.show_arrows = True
        self.last_error: str | None = None
        self.last_update_seconds = math.nan
        self.fit_worker: FitWorker | None = None
        self.fit_outcome: FitOutcome | None = None
        self._fit_field_pending: Any = None
        self._drag_key: tuple | None = None
        self._last_step = -math.inf
        self._gizmos: dict[tuple, Any] = {}
        self._labels: dict[tuple, Any] = {}
        self._nodes: dict[str, Any] = {}
        self._controls: list[Any] = []
        self._control_handles: dict[tuple, Any] = {}
        self._control_paths: dict[str, tuple] = {}
        self._structure: Any = None
        self._lock = threading.RLock()
        self._stopped = False
        self._unresolved_shown = 0
        self.verbose = verbose
        self.token = secrets.token_urlsafe(32) if token else None
        with self._quiet():
            self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.host = host
        self._jobs = _Jobs(self._report_error)
        try:
            # Before anything of the scene is served.
            install_gate(self.server, Gate(host, self.port, self.token))
            screen_gui_updates(self.server, self._screen)
            self._frame_camera()
            self._build_static_gui()
            self._rebuild()
        except BaseException:
            self._jobs.stop()
            with self._quiet():
                self.server.stop()
            raise
        self._ticker = threading.Thread(target=self._play_loop, name="flowjax-play", daemon=True)
        self._tick_stop = threading.Event()
        self._ticker.start()

    # -- public -------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The page's address, with the session's token: `http://127.0.0.1:PORT/?token=...`
        (without the query when the editor was started with `token=False`)."""
        return self._address("http") + (f"?token={self.token}" if self.token else "")

    def _address(self, scheme: str) -> str:
        host = self.host if self.host not in WILDCARD else "127.0.0.1"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"{scheme}://{host}:{self.port}/"

    @property
    def _embed_url(self) -> str:
        # In a notebook the page is a frame inside another site's page, where the
        # browser may withhold the token's cookie (SameSite): give viser's client the
        # websocket's address with the token (its `websocket` query parameter).
        if self.token is None:
            return self.url
        ws = self._address("ws") + f"?token={self.token}"
        return f"{self.url}&websocket={urllib.parse.quote(ws, safe='')}"

    def show(self, height: int = 600):
        """Show the editor inside a Jupyter notebook (an IFrame of the live page).

        **Returns:** the IPython display object (also displayed).
        """
        from IPython.display import IFrame, display

        frame = IFrame(self._embed_url, width="100%", height=height)
        display(frame)
        return frame

    def _repr_html_(self) -> str:
        return (
            f'<iframe src="{html.escape(self._embed_url)}" width="100%" height="600" '
            'style="border: 1px solid #ddd"></iframe>'
        )

    def wait(self) -> None:
        """Block until Ctrl-C (or until `stop()` is called from another thread)."""
        try:
            while not self._stopped:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass

    def sync(self, timeout: float = 120.0) -> bool:
        """Wait until every pending edit and preview update is done."""
        return self._jobs.wait_idle(timeout)

    def stop(self) -> None:
        """Stop the fit (if running), the player and the server."""
        if self._stopped:
            return
        self._stopped = True
        if self.fit_worker is not None:
            self.fit_worker.cancel()
            self.fit_worker.join(timeout=60)
        self._tick_stop.set()
        self._ticker.join(timeout=10)
        self._jobs.stop()
        with self._quiet():
            self.server.stop()

    def _quiet(self):
        # viser prints a banner and a goodbye on stdout; `flowjax edit` prints the address.
        return (
            contextlib.nullcontext() if self.verbose else contextlib.redirect_stdout(io.StringIO())
        )

    def __enter__(self) -> "Editor":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- edits (each runs on the job thread) ---------------------------------------------------

    def set_value(self, path: tuple, value: Any, *, merge: Any = None, gui: bool = True) -> None:
        """Set a value of the scene document and update the view (as a control does)."""
        with self._lock:
            self.model.set(tuple(path), value, merge=merge)
            self._after_edit(gui=gui)

    def drag(self, path: tuple, position: Any, phase: str = "update") -> None:
        """Move the point at `path` (a control point, a position) as a gizmo drag does:
        the updates of one drag (`phase` `"start"`, `"update"`, `"end"`) make one undo
        step; the preview follows every update."""
        path = tuple(path)
        with self._lock:
            start = time.perf_counter()
            value = [float(x) for x in np.asarray(position, float).reshape(3)]
            if phase == "start" or self._drag_key != path:
                self.model.end_merge()
                self._drag_key = path
            self.model.set(path, value, merge=("drag", path))
            if phase == "end":
                self.model.end_merge()
                self._drag_key = None
            self._after_edit(gui=phase == "end", moving=phase != "end")
            self.last_update_seconds = time.perf_counter() - start

    def undo(self) -> None:
        """Undo the last edit (a whole drag, a fit, an added primitive, ...)."""
        with self._lock:
            self.model.undo()
            self._after_edit(gui=True, resimulate=True)

    def redo(self) -> None:
        """Redo the last undone edit."""
        with self._lock:
            self.model.redo()
            self._after_edit(gui=True, resimulate=True)

    def add_primitive(self, kind: str) -> None:
        """Add a primitive of `kind` (`"spline_flow"`, `"source"`, `"line_vortex"`,
        `"turbulence"`, ...) with default values, at the arrow plane's centre."""
        with self._lock:
            at = np.asarray(self.preview.plane_origin)
            self.model.add_primitive(new_primitive(kind, self.model.unique_name(kind), at))
            self._after_edit(gui=True, resimulate=True)

    def delete_primitive(self, which: str | int) -> None:
        """Delete the primitive named `which` (given an index, the one at that index in
        file order now)."""
        with self._lock:
            self.model.delete_primitive(self._name("primitives", which))
            self._after_edit(gui=True, resimulate=True)

    def add_emitter(self, kind: str) -> None:
        """Add an emitter of `kind` (`"disc"`, `"point"` or `"sphere"`) at the trace disc."""
        with self._lock:
            at = np.asarray(self.preview.disc_center)
            self.model.add_emitter(new_emitter(kind, at))
            self._after_edit(gui=True, resimulate=True)

    def delete_emitter(self, which: str | int) -> None:
        """Delete the emitter named `which` (given an index, the one at that index now)."""
        with self._lock:
            self.model.delete_emitter(self._name("emitters", which))
            self._after_edit(gui=True, resimulate=True)

    def _name(self, section: str, which: str | int) -> str:
        # What an edit is addressed to: a name, which stays right while the edit waits
        # behind another that deletes something before it.
        if isinstance(which, str):
            return which
        i = self.model._index(section, which)
        return self.model._doc[section][i]["name"]

    def save(self) -> Path:
        """Write the scene to `save_to` (atomically)."""
        with self._lock:
            path = self.model.save(self.save_path)
            self._status(f"saved {path}")
            return path

    def seek(self, frame: int) -> None:
        """Show `frame` of the particle animation (simulated from the first frame)."""
        with self._lock:
            self.preview.seek(frame)
            self._draw_preview()

    def play(self, on: bool = True) -> None:
        """Play (or pause) the particle animation, at the scene's frame rate."""
        self.playing = bool(on)
        if hasattr(self, "_play_button"):
            self._play_button.label = "Pause" if self.playing else "Play"

    def start_fit(self, **overrides: Any) -> FitWorker:
        """Fit the scene's parameters to its targets in the background (the preview
        follows the fit); `cancel_fit` stops it and keeps the best so far."""
        with self._lock:
            if self.fit_worker is not None and self.fit_worker.running:
                raise EditError(["fit: a fit is already running"])
            self.fit_outcome = None
            self._fit_version = self.model.version
            self.fit_worker = FitWorker(
                self.model.scene,
                on_progress=self._on_fit_progress,
                on_done=self._on_fit_done,
                **overrides,
            )
            self._fit_status(
                f"fitting {', '.join(f'{a}.{b}' for a, b in self.model.scene.fit.parameters)} ..."
            )
            self._set_fit_buttons(running=True)
            return self.fit_worker.start()

    def cancel_fit(self) -> None:
        """Stop the running fit after its current step; the best parameters found so far
        are kept (as one undoable edit)."""
        if self.fit_worker is not None:
            self.fit_worker.cancel()

    # -- internals: updates ------------------------------------------------------------------

    def _after_edit(self, *, gui: bool, moving: bool = False, resimulate: bool = False) -> None:
        self.preview.set_scene(self.model.scene)
        structure = self._structure_of()
        if structure != self._structure:
            # A new primitive, emitter or target, or one removed: draw everything anew.
            self._rebuild()
            return
        if resimulate:
            self.preview.seek(self.preview.frame)
        elif self.playing:
            # The particles carry on in the new field: this update is the next frame.
            self.preview.step()
            self._last_step = time.monotonic()
        elif not moving:
            self.preview.seek(self.preview.frame)
        self._draw_scene_objects()
        if gui:
            self._sync_gui_values()
        self._draw_preview()
        self._status("")

    def _structure_of(self) -> Any:
        doc = self.model._doc
        prims = tuple(
            (
                p["kind"],
                p.get("name"),
                len(p.get("spline", {}).get("control_points", [])),
                len(p.get("sources", [])),
                tuple(sorted(p)),
            )
            for p in doc["primitives"]
        )
        ems = tuple((e["kind"], tuple(sorted(e))) for e in doc.get("emitters", []))
        tgs = tuple((t["kind"], t.get("region", {}).get("kind")) for t in doc.get("targets", []))
        return prims, ems, tgs

    def _rebuild(self) -> None:
        with self.server.atomic():
            for h in list(self._gizmos.values()) + list(self._nodes.values()):
                h.remove()
            self._gizmos.clear()
            self._nodes.clear()
            self._labels.clear()
            self.preview.seek(self.preview.frame)
            self._draw_scene_objects()
            self._build_controls()
            self._draw_preview()
            self._frame_slider.max = max(self.preview.n_frames, 1)
        self._structure = self._structure_of()

    def _draw_preview(self) -> None:
        frame = self.preview.snapshot()
        if frame.unresolved != self._unresolved_shown:
            self._unresolved_shown = frame.unresolved
            if frame.unresolved:
                self._status(
                    f"{frame.unresolved} emitted particles stopped: a step could not resolve "
                    "the flow where they were (a singular core, as of a source or sink with "
                    "core_radius 0)"
                )
        sc = self.server.scene
        size = float(self.preview.plane_size)
        parts = {
            "particles": (frame.particles, self.show_particles),
            "traces": (frame.traces, self.show_traces),
            "arrows": (frame.arrows, self.show_arrows),
        }
        with self.server.atomic():
            pts, vis = parts["particles"]
            pts = pts if pts.shape[0] else np.zeros((1, 3))
            self._update_node(
                "/preview/particles",
                lambda: sc.add_point_cloud(
                    "/preview/particles", pts, _COLORS["particles"], point_size=0.012 * size
                ),
                points=pts.astype(np.float32),
                visible=vis and frame.particles.shape[0] > 0,
            )
            tr, vis = parts["traces"]
            segs = np.stack([tr[:, :-1], tr[:, 1:]], axis=2).reshape(-1, 2, 3).astype(np.float32)
            self._update_node(
                "/preview/traces",
                lambda: sc.add_line_segments(
                    "/preview/traces",
                    segs,
                    _COLORS["traces"],
                    thickness=2.0,
                    thickness_units="screen",
                ),
                points=segs,
                visible=vis,
            )
            ar, vis = parts["arrows"]
            ar = ar.astype(np.float32)
            self._update_node(
                "/preview/arrows",
                lambda: sc.add_arrows(
                    "/preview/arrows",
                    ar,
                    _COLORS["arrows"],
                    shaft_radius=0.002 * size,
                    head_radius=0.005 * size,
                    head_length=0.012 * size,
                ),
                points=ar,
                visible=vis,
            )
            paths = frame.paths
            if paths.shape[1]:
                p = np.transpose(paths, (1, 0, 2))
                segs = np.stack([p[:, :-1], p[:, 1:]], axis=2).reshape(-1, 2, 3)
                segs = segs.astype(np.float32)
                self._update_node(
                    "/preview/paths",
                    lambda: sc.add_line_segments(
                        "/preview/paths",
                        segs,
                        _COLORS["paths"],
                        thickness=2.0,
                        thickness_units="screen",
                    ),
                    points=segs,
                )
                k = min(
                    int(round((frame.time - self.model.scene.t0) / self.model.scene.dt)),
                    paths.shape[0] - 1,
                )
                now = paths[max(k, 0)].astype(np.float32)
                self._update_node(
                    "/preview/seeds_now",
                    lambda: sc.add_point_cloud(
                        "/preview/seeds_now", now, _COLORS["paths"], point_size=0.03 * size
                    ),
                    points=now,
                )
        self._time_text.value = (
            f"frame {frame.frame} / {self.preview.n_frames}, t = {frame.time:.3f} s"
        )
        if self._frame_slider.value != frame.frame:
            self._frame_slider.value = frame.frame

    def _update_node(self, name: str, make: Callable[[], Any], **props: Any) -> None:
        h = self._nodes.get(name)
        if h is None:
            h = make()
            self._nodes[name] = h
        for k, v in props.items():
            setattr(h, k, v)

    # -- internals: the 3D scene --------------------------------------------------------------

    def _gizmo(self, path: tuple, position: Any, scale: float, label: str | None = None) -> None:
        pos = np.asarray(position, float).reshape(3)
        h = self._gizmos.get(path)
        if h is None:
            h = self.server.scene.add_transform_controls(
                _gizmo_name(path),
                scale=scale,
                disable_rotations=True,
                position=pos,
                depth_test=False,
            )
            h.on_update(lambda ev, p=path: self._on_gizmo(p, ev))
            self._gizmos[path] = h
        elif path != self._drag_key:
            h.position = pos
        if label is not None and path not in self._labels:
            # A child of the gizmo, so it moves with it and goes when the gizmo goes.
            self._labels[path] = self.server.scene.add_label(_gizmo_name(path) + "/label", label)

    def _on_gizmo(self, path: tuple, event: Any) -> None:
        if event.client is None:
            return
        try:
            position = page_vector(event.target.position, 3, self.model.where(path))
        except EditError as e:
            self._jobs.submit(None, lambda e=e: self._refuse(None, e))
            return
        phase = getattr(event, "phase", "update")
        key = ("drag", path) if phase == "update" else None
        self._jobs.submit(key, lambda: self.drag(path, position, phase))

    def _draw_scene_objects(self) -> None:
        sc = self.server.scene
        doc = self.model._doc
        lo, hi = scene_extent(self.model.scene)
        size = float(np.max(hi - lo))
        g = 0.05 * size
        for i, p in enumerate(doc["primitives"]):
            # Gizmos address the primitive by name (see `SceneModel`).
            kind, name = p["kind"], p["name"]
            if kind == "spline_flow":
                cps = p["spline"].get("control_points")
                # A spline drawn `from_target` has a count here, not points to drag.
                for j, cp in enumerate(cps if isinstance(cps, list) else []):
                    if isinstance(cp, list):
                        self._gizmo(
                            ("primitives", name, "spline", "control_points", j),
                            cp,
                            0.6 * g,
                            f"{name}[{j}]" if j == 0 else None,
                        )
                flow = self.model.scene.field.fields[i]
                spline = getattr(
                    flow, "spline", getattr(getattr(flow, "field", None), "spline", None)
                )
                if spline is not None and not spline.is_moving:
                    curve = np.asarray(_curve(spline))
                    segs = np.stack([curve[:-1], curve[1:]], axis=1).astype(np.float32)
                    self._update_node(
                        f"/scene/spline{i}",
                        lambda s=segs, i=i: sc.add_line_segments(
                            f"/scene/spline{i}",
                            s,
                            _COLORS["spline"],
                            thickness=3.0,
                            thickness_units="screen",
                        ),
                        points=segs,
                    )
            elif kind == "turbulence":
                for j, src in enumerate(p.get("sources", [])):
                    reg = src.get("region", {})
                    key = {"point": "position", "sphere": "center"}.get(reg.get("kind"))
                    if key and isinstance(reg.get(key), list):
                        self._gizmo(
                            ("primitives", name, "sources", j, "region", key),
                            reg[key],
                            g,
                            f"{name} source {j}",
                        )
            elif isinstance(p.get("position"), list):
                self._gizmo(("primitives", name, "position"), p["position"], g, name)
        for e in doc.get("emitters", []):
            key = "position" if "position" in e else "center" if "center" in e else None
            if key and isinstance(e[key], list):
                self._gizmo(("emitters", e["name"], key), e[key], g, e["name"])
        for j, em in enumerate(self.model.scene.emitters):
            mesh = getattr(em, "mesh", None)
            if mesh is not None and f"/scene/mesh{j}" not in self._nodes:
                v = np.asarray(mesh.vertices)
                v = v[0] if v.ndim == 3 else v
                self._nodes[f"/scene/mesh{j}"] = sc.add_mesh_simple(
                    f"/scene/mesh{j}",
                    v.astype(np.float32),
                    np.asarray(mesh.faces, np.uint32),
                    color=_COLORS["mesh"],
                    opacity=0.6,
                )
        for j, t in enumerate(doc.get("targets", [])):
            name = t.get("name", t["kind"])
            if t["kind"] == "path" and f"/targets/{j}" not in self._nodes:
                path = np.asarray(t["path"], np.float32)
                segs = np.stack([path[:-1], path[1:]], axis=1)
                self._nodes[f"/targets/{j}"] = sc.add_line_segments(
                    f"/targets/{j}",
                    segs,
                    _COLORS["target"],
                    thickness=4.0,
                    thickness_units="screen",
                )
            reg = t.get("region")
            if isinstance(reg, dict):
                color = _COLORS["reach" if t["kind"] == "reach" else "avoid"]
                node = f"/targets/{j}/region"
                if reg.get("kind") == "box":
                    lower, upper = np.asarray(reg["lower"]), np.asarray(reg["upper"])
                    self._update_node(
                        node,
                        lambda c=color, n=node, d=upper - lower: sc.add_box(
                            n, c, tuple(d), wireframe=True
                        ),
                        position=(lower + upper) / 2,
                        dimensions=tuple(upper - lower),
                    )
                elif reg.get("kind") == "sphere":
                    self._update_node(
                        node,
                        lambda c=color, n=node, r=float(reg["radius"]): sc.add_icosphere(
                            n, r, c, wireframe=True
                        ),
                        position=np.asarray(reg["center"], float),
                    )
                    self._gizmo(("targets", j, "region", "center"), reg["center"], g, name)
        self._gizmo_tools(size)

    def _gizmo_tools(self, size: float) -> None:
        sc = self.server.scene
        if "disc" not in self._nodes:
            h = sc.add_transform_controls(
                "/tools/disc",
                scale=0.1 * size,
                disable_rotations=True,
                position=np.asarray(self.preview.disc_center, float),
                depth_test=False,
            )
            h.on_update(
                lambda ev: (
                    ev.client is not None
                    and self._jobs.submit(
                        ("tool", "disc"), lambda: self._move_tool("disc", ev.target)
                    )
                )
            )
            self._nodes["disc"] = h
            sc.add_label("/tools/disc/label", "trace disc")
            p = sc.add_transform_controls(
                "/tools/plane",
                scale=0.12 * size,
                position=np.asarray(self.preview.plane_origin, float),
                wxyz=_wxyz_from_normal(np.asarray(self.preview.plane_normal, float)),
                depth_test=False,
            )
            p.on_update(
                lambda ev: (
                    ev.client is not None
                    and self._jobs.submit(
                        ("tool", "plane"), lambda: self._move_tool("plane", ev.target)
                    )
                )
            )
            self._nodes["plane"] = p
            sc.add_label("/tools/plane/label", "arrow plane")

    def _move_tool(self, which: str, handle: Any) -> None:
        import jax.numpy as jnp

        with self._lock:
            try:
                position = page_vector(handle.position, 3, f"{which} position")
                wxyz = page_vector(handle.wxyz, 4, f"{which} orientation")
            except EditError as e:
                self._refuse(None, e)
                return
            pos = jnp.asarray(position, self.preview.disc_center.dtype)
            if which == "disc":
                self.preview.disc_center = pos
            else:
                self.preview.plane_origin = pos
                normal = _normal_from_wxyz(wxyz)
                self.preview.plane_normal = jnp.asarray(normal, pos.dtype)
            self._draw_preview()

    # -- internals: the GUI -------------------------------------------------------------------

    def _build_static_gui(self) -> None:
        gui = self.server.gui
        scene = self.model.scene
        gui.add_markdown(
            f"**flowjax editor**: `{self.model.path.name}`"
            + (f" ({scene.name})" if scene.name else "")
        )
        self._status_md = gui.add_markdown("ready")
        with gui.add_folder("File"):
            save = gui.add_button("Save")
            save.on_click(lambda ev: self._jobs.submit(None, self.save))
            undo = gui.add_button("Undo")
            undo.on_click(lambda ev: self._jobs.submit(None, self.undo))
            redo = gui.add_button("Redo")
            redo.on_click(lambda ev: self._jobs.submit(None, self.redo))
        with gui.add_folder("Time"):
            self._play_button = gui.add_button("Play")
            self._play_button.on_click(lambda ev: self.play(not self.playing))
            self._frame_slider = gui.add_slider("frame", 0, max(self.preview.n_frames, 1), 1, 0)

            def on_frame(ev):
                if ev.client is None:
                    return
                k = int(ev.target.value)
                self._jobs.submit(("seek",), lambda: self.seek(k))

            self._frame_slider.on_update(on_frame)
            self._time_text = gui.add_text("time", "frame 0", disabled=True)
        with gui.add_folder("Inspect"):
            for name, attr in (
                ("particles", "show_particles"),
                ("traces", "show_traces"),
                ("arrows", "show_arrows"),
            ):
                cb = gui.add_checkbox(f"show {name}", True)

                def toggle(ev, attr=attr):
                    setattr(self, attr, bool(ev.target.value))
                    self._jobs.submit(("draw",), self._draw_preview_locked)

                cb.on_update(toggle)
            size = float(self.preview.plane_size)
            disc = gui.add_slider(
                "trace disc radius", 0.0, 0.5 * size, 0.001 * size, float(self.preview.disc_radius)
            )
            disc.on_update(
                lambda ev: self._jobs.submit(
                    ("disc radius",),
                    lambda v=float(ev.target.value): self._set_tool("disc_radius", v),
                )
            )
            length = gui.add_slider(
                "trace length",
                0.01 * size,
                5.0 * size,
                0.01 * size,
                float(self.preview.trace_length),
            )
            length.on_update(
                lambda ev: self._jobs.submit(
                    ("trace length",),
                    lambda v=float(ev.target.value): self._set_tool("trace_length", v),
                )
            )
            plane = gui.add_slider(
                "arrow plane size",
                0.05 * size,
                4.0 * size,
                0.01 * size,
                float(self.preview.plane_size),
            )
            plane.on_update(
                lambda ev: self._jobs.submit(
                    ("plane size",),
                    lambda v=float(ev.target.value): self._set_tool("plane_size", v),
                )
            )
        with gui.add_folder("Fit"):
            self._fit_button = gui.add_button("Fit to targets")
            self._fit_button.on_click(lambda ev: self._jobs.submit(None, self._start_fit_safe))
            self._cancel_button = gui.add_button("Cancel fit", disabled=True)
            self._cancel_button.on_click(lambda ev: self.cancel_fit())
            self._fit_bar = gui.add_progress_bar(0.0)
            self._fit_md = gui.add_markdown(
                "fits: " + (", ".join(f"`{a}.{b}`" for a, b in scene.fit.parameters) or "nothing")
            )
        self._prims_folder = gui.add_folder("Primitives")
        self._emitters_folder = gui.add_folder("Emitters")

    def _frame_camera(self) -> None:
        # z is up in scene files; look at the scene from the front-left, above.
        lo, hi = scene_extent(self.model.scene)
        mid, size = (lo + hi) / 2, float(np.max(hi - lo))
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.look_at = mid
        cam.position = mid + size * np.array([0.25, -1.1, 0.55])
        cam.up = (0.0, 0.0, 1.0)

    def _draw_preview_locked(self) -> None:
        with self._lock:
            self._draw_preview()

    def _set_tool(self, attr: str, value: float) -> None:
        import jax.numpy as jnp

        with self._lock:
            setattr(self.preview, attr, jnp.asarray(value, self.preview.disc_center.dtype))
            self._draw_preview()

    def _build_controls(self) -> None:
        gui = self.server.gui
        for h in self._controls:
            h.remove()
        self._controls = []
        self._control_handles = {}
        self._control_paths = {}
        doc = self.model._doc
        # Every control and button addresses its primitive or emitter by name: a click
        # waits its turn behind the edits before it, which may delete one before it.
        with self._prims_folder:
            for i, p in enumerate(doc["primitives"]):
                name = p["name"]
                folder = gui.add_folder(f"{name} ({p['kind']})", expand_by_default=i == 0)
                self._controls.append(folder)
                with folder:
                    for c in self.model.controls(name):
                        self._add_control(c)
                    if p["kind"] == "spline_flow" and isinstance(
                        p["spline"].get("control_points"), list
                    ):
                        with gui.add_folder("control points", expand_by_default=False):
                            for j, cp in enumerate(p["spline"]["control_points"]):
                                path = ("primitives", name, "spline", "control_points", j)
                                self._add_vector(path, f"point {j}", cp)
                    delete = gui.add_button(f"Delete {name}", color="red")
                    delete.on_click(
                        lambda ev, name=name: self._jobs.submit(
                            None, lambda: self._safe(lambda: self.delete_primitive(name))
                        )
                    )
            kind = gui.add_dropdown("new primitive", NEW_KINDS, initial_value="source")
            add = gui.add_button("Add primitive")
            add.on_click(
                lambda ev: self._jobs.submit(
                    None, lambda k=kind.value: self._safe(lambda: self.add_primitive(k))
                )
            )
            self._controls += [kind, add]
        with self._emitters_folder:
            for e in doc.get("emitters", []):
                name = e["name"]
                folder = gui.add_folder(f"{name} ({e['kind']})")
                self._controls.append(folder)
                with folder:
                    for key in ("position", "center", "normal"):
                        if isinstance(e.get(key), list):
                            self._add_vector(("emitters", name, key), key, e[key])
                    for key in ("radius", "rate", "lifetime"):
                        if isinstance(e.get(key), int | float):
                            self._add_number(("emitters", name, key), key, e[key], nonnegative=True)
                    delete = gui.add_button(f"Delete {name}", color="red")
                    delete.on_click(
                        lambda ev, name=name: self._jobs.submit(
                            None, lambda: self._safe(lambda: self.delete_emitter(name))
                        )
                    )
            ekind = gui.add_dropdown(
                "new emitter", ("disc", "point", "sphere"), initial_value="disc"
            )
            eadd = gui.add_button("Add emitter")
            eadd.on_click(
                lambda ev: self._jobs.submit(
                    None, lambda k=ekind.value: self._safe(lambda: self.add_emitter(k))
                )
            )
            self._controls += [ekind, eadd]

    def _add_control(self, c) -> None:
        gui = self.server.gui
        if c.kind == "scalar":
            self._add_number(
                c.path,
                c.label,
                c.value,
                positive=c.positive,
                nonnegative=c.nonnegative,
                editor_range=c.editor_range,
            )
        elif c.kind == "vector":
            self._add_vector(c.path, c.label, c.value)
        elif c.kind == "integer":
            # An integer option (a spline's quadrature order), over its declared range.
            v = int(c.value)
            lo, hi = c.editor_range or (1, 16)
            h = gui.add_slider(c.label, min(lo, v), max(hi, v), 1, v)
            self._bind(h, c.path, int)
        elif c.kind == "choice":
            h = gui.add_dropdown(c.label, c.choices, initial_value=str(c.value))
            self._bind(h, c.path, str)
        elif c.kind == "list":
            text = ", ".join(f"{float(x):g}" for x in c.value)
            h = gui.add_text(c.label, text, hint="one number per control point")
            self._bind(
                h,
                c.path,
                lambda s: [float(x) for x in str(s).replace(";", ",").split(",") if x.strip()],
            )
        else:  # keyframes: shown, edited in the file
            gui.add_markdown(f"`{c.label}`: keyframed (edit in the scene file)")

    def _add_number(
        self, path, label, value, *, positive=False, nonnegative=False, editor_range=None
    ) -> None:
        gui = self.server.gui
        v = float(value)
        if label == "weight":
            # A blending weight c_i (eq. 4.19): 0 switches the primitive off.
            h = gui.add_slider(label, min(0.0, v), max(2.0, v), 0.001, v)
        elif editor_range is not None:
            # The range the primitive's schema declares, widened to hold the value.
            lo, hi = min(editor_range[0], v), max(editor_range[1], v)
            h = gui.add_slider(label, lo, hi, (hi - lo) / 1000.0 or 0.001, v)
        elif label in _SLIDERS:
            # Strengths, radii, rates: a slider up to four times the starting value
            # (larger values are for the scene file; the range is set when the
            # controls are built).
            top = max(4.0 * abs(v), 1.0)
            lo = 0.0 if (positive or nonnegative) else -top
            h = gui.add_slider(label, lo, top, top / 1000.0, v)
        else:
            h = gui.add_number(label, v, step=0.001)
        self._bind(h, path, float)

    def _add_vector(self, path, label, value) -> None:
        h = self.server.gui.add_vector3(label, tuple(float(x) for x in value), step=0.001)
        self._bind(h, path, lambda v: [float(x) for x in v])

    def _bind(self, handle: Any, path: tuple, convert: Callable[[Any], Any]) -> None:
        # Not in `_controls`: removing its folder removes it.
        self._control_handles[path] = (handle, convert)
        self._control_paths[handle._impl.uuid] = path

        def on_update(ev):
            if ev.client is None:
                return
            try:
                value = convert(ev.target.value)
            except ValueError as e:
                self._status(f"**{'.'.join(map(str, path))}**: {e}")
                return
            self._jobs.submit(
                ("set", path),
                lambda: self._safe(
                    lambda: self.set_value(path, value, merge=("set", path), gui=False)
                ),
            )

        handle.on_update(on_update)

    def _sync_gui_values(self) -> None:
        # After undo, redo, a gizmo drag or a fit: show the document's values.
        for path, (handle, convert) in getattr(self, "_control_handles", {}).items():
            try:
                v = self.model.get(path)
            except EditError:
                continue
            try:
                if isinstance(v, list) and v and not isinstance(v[0], list) and len(v) != 3:
                    v = ", ".join(f"{float(x):g}" for x in v)
                elif isinstance(v, list):
                    v = tuple(float(x) for x in v)
                if not isinstance(v, dict):
                    handle.value = v
            except (TypeError, ValueError):
                pass

    def _screen(self, message: Any) -> bool:
        # Runs on viser's event loop for every GUI update from a page, before viser
        # casts the value to the control's type: refuse values of the wrong kind.
        handle = self.server.gui._gui_input_handle_from_uuid.get(message.uuid)
        if handle is None:
            return True  # viser ignores it
        path = self._control_paths.get(message.uuid)
        where = self.model.where(path) if path is not None else repr(getattr(handle, "label", "?"))
        try:
            if set(message.updates) != {"value"}:
                raise EditError([f"{where}: the page may set a control's value only"])
            if getattr(handle, "disabled", False):
                raise EditError([f"{where}: the control is disabled"])
            if not handle._impl.is_button:
                page_value(message.updates["value"], handle._impl.value, where)
        except EditError as e:
            self._jobs.submit(None, lambda e=e: self._refuse(handle, e))
            return False
        return True

    def _refuse(self, handle: Any, e: EditError) -> None:
        # A value from the page that is not applied: say why, and show the scene's.
        with self._lock:
            self.last_error = "; ".join(e.problems)
            self._status("**not applied**: " + self.last_error)
            if handle is not None and not handle._impl.removed:
                show_value(handle)
            self._sync_gui_values()

    def _safe(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except EditError as e:
            self._status("**not applied**: " + "; ".join(e.problems))
            # Put the controls back to the document's values.
            with self._lock:
                self._sync_gui_values()

    def _status(self, text: str) -> None:
        dirty = " (unsaved edits)" if self.model.dirty else ""
        self._status_md.content = (text or "ready") + dirty

    def _report_error(self, e: BaseException) -> None:
        if isinstance(e, EditError):
            msg = "; ".join(e.problems)
        else:
            msg = f"{type(e).__name__}: {e}"
            traceback.print_exception(e, file=sys.stderr)
        self.last_error = msg
        try:
            self._status(f"**error**: {msg}")
        except Exception:  # the page may be gone while shutting down
            pass

    # -- internals: playing and fitting -------------------------------------------------------

    def _play_loop(self) -> None:
        while not self._tick_stop.is_set():
            dt = max(float(self.preview.dt), 1.0 / 60.0)
            self._tick_stop.wait(dt)
            if self.playing and not self._tick_stop.is_set():
                self._jobs.submit(("tick",), self._tick)
            pending = self._fit_field_pending
            if pending is not None:
                self._fit_field_pending = None
                self._jobs.submit(("fit preview",), lambda f=pending: self._show_fit_field(f))

    def _tick(self) -> None:
        with self._lock:
            if time.monotonic() - self._last_step < 0.8 * float(self.preview.dt):
                return  # an edit has just played this frame
            self.preview.step()
            self._last_step = time.monotonic()
            self._draw_preview()

    def _start_fit_safe(self) -> None:
        try:
            self.start_fit()
        except (EditError, ValueError) as e:
            self._fit_status(f"**cannot fit**: {e}")

    def _set_fit_buttons(self, running: bool) -> None:
        self._fit_button.disabled = running
        self._cancel_button.disabled = not running

    def _fit_status(self, text: str) -> None:
        self._fit_md.content = text

    def _on_fit_progress(self, p: FitProgress) -> None:
        self._fit_bar.value = 100.0 * p.step / max(p.max_steps, 1)
        self._fit_status(
            f"step {p.step} / {p.max_steps}: loss {p.loss:.4g}, best {p.best_loss:.4g} "
            f"({p.seconds:.1f} s)"
        )
        if p.field is not None:
            self._fit_field_pending = p.field

    def _show_fit_field(self, field: Any) -> None:
        # The preview follows the fit without touching the document (and its undo).
        with self._lock:
            if self.fit_worker is None or not self.fit_worker.running:
                return
            if self.model.version != self._fit_version:
                return  # edited during the fit: show the edits, not the stale fit
            scene = self.model.scene.with_field(field)
            self.preview.set_scene(scene)
            self.preview.seek(self.preview.frame)
            self._draw_preview()

    def _on_fit_done(self, outcome: FitOutcome) -> None:
        def apply():
            try:
                _apply()
            finally:
                # Set last, so that whoever waits for it sees the outcome applied.
                self.fit_outcome = outcome

        def _apply():
            with self._lock:
                self._fit_field_pending = None
                self._set_fit_buttons(running=False)
                self._fit_bar.value = 100.0
                if outcome.result == "error" or not math.isfinite(outcome.loss):
                    self._fit_status(f"**fit failed**: {outcome.message}")
                    self.preview.set_scene(self.model.scene)
                    self._draw_preview()
                    return
                if self.model.version != self._fit_version:
                    # The scene was edited while the fit ran: the fit's parameters belong
                    # to the scene it started from, so they would undo those edits.
                    self._fit_status(
                        f"fit {outcome.result} (loss {outcome.loss:.4g}), **not applied**: "
                        "the scene was edited during the fit; fit again"
                    )
                    self.preview.set_scene(self.model.scene)
                    self._draw_preview()
                    return
                self.model.apply_field(outcome.field)
                self._after_edit(gui=True, resimulate=True)
                self._fit_status(
                    f"fit {outcome.result}: {outcome.message}; kept loss {outcome.loss:.4g} "
                    f"after {outcome.steps} steps in {outcome.seconds:.1f} s (Undo reverts it)"
                )

        self._jobs.submit(None, apply)


@eqx.filter_jit
def _curve(spline: Any) -> Any:
    # 160 points along the spline, for drawing it (compiled: eager evaluation of the
    # basis functions would cost more than the whole preview update).
    a, b = spline.domain
    return spline.evaluate(a + (b - a) * jnp.linspace(0.0, 1.0, 160, dtype=a.dtype))


def _wxyz_from_normal(n: np.ndarray) -> np.ndarray:
    # The rotation taking z to n (the arrow plane's normal is its local z axis).
    n = n / max(np.linalg.norm(n), 1e-12)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ n)
    if c < -1 + 1e-9:
        return np.array([0.0, 1.0, 0.0, 0.0])
    axis = np.cross(z, n)
    w = 1.0 + c
    q = np.array([w, *axis])
    return q / np.linalg.norm(q)


def _normal_from_wxyz(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / max(np.linalg.norm(q), 1e-12)
    # The third column of the rotation matrix: where local z goes.
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
