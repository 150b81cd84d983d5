"""The MuJoCo scene of an episode in 3-D with viser: live server or a self-contained HTML page.

What is drawn, at step t of an :class:`~trivla_min.data.episode_log.EpisodeLog`::

    /scene/geom_<i>    every geom MuJoCo draws by default (groups 0-2, alpha > 0) as a triangle
                       mesh in its geom frame, posed by data.geom_xpos / geom_xmat after
                       mj_setState(sim_t) + mj_forward: mesh geoms from model.mesh_vert/face,
                       primitives (box, sphere, capsule, cylinder, ellipsoid, plane) triangulated
                       with trimesh; visible sites (goal markers) likewise as /scene/site_<i>
    /ee/executed       line segments q_0[:3] .. q_t[:3] (blue), the hand's real path so far
    /ee/predicted      the latest predicted chunk's path (chunk_to_ee_path, orange)
    /cameras/static    frustum of the static camera with its image s_t^static
    /cameras/wrist     frustum of the wrist camera (moves with the hand) with s_t^wrist
    /label             task, instruction, step and success (for a chain: the subtask in force,
                       its instruction and how it ended)

The composed chain scene (task "chains", trivla_min.sim.chain_scene) is rebuilt from the layout
in ``log.meta["layout"]`` (viz.chain.chain_episode_log); geoms whose colour the simulator changes
(its lamp, on / off) are recoloured at every step.

MuJoCo cameras look along their -z axis with y up; viser frustums use OpenCV's (+z forward,
y down): R_cv = R_mj diag(1, -1, -1). MetaWorld's corner cameras are turned 180 degrees to make
their images upright (trivla_min.sim.env), which is R_mj diag(-1, 1, -1).

``serve(log)`` starts a server (127.0.0.1 unless told otherwise) with a step slider and a play
checkbox; ``export_html(log, path)`` records every step through viser's scene serializer and
writes one HTML file that plays back in a browser with no Python process.
"""

from __future__ import annotations

import contextlib
import io
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from trivla_min.sim.chain_scene import ChainEnv
from trivla_min.sim.embodiment import ROTATED_CAMERAS
from trivla_min.sim.env import MetaWorldEnv

VISIBLE_GROUPS = (0, 1, 2)  # mjvOption's default geomgroup/sitegroup: what the renderer shows
PLANE_HALF_SIZE = 1.0  # m; an infinite MuJoCo plane (size 0) is drawn this big
EXECUTED_COLOR = (40, 110, 230)
PREDICTED_COLOR = (250, 140, 20)
DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's default geom rgba


@dataclass
class SceneGeom:
    """One drawable element: vertices (V, 3) float32 in its own frame, faces (F, 3) uint32."""

    name: str  # scene-tree name, e.g. "geom_12_drawer"
    kind: str  # "geom" or "site"
    index: int  # geom or site id in the model
    vertices: np.ndarray
    faces: np.ndarray
    rgba: np.ndarray  # (4,) float in [0, 1]


def _primitive(gtype: int, size: np.ndarray):
    """Triangulate a MuJoCo primitive of ``size`` (model.geom_size row) in its own frame."""
    import trimesh

    t = mujoco.mjtGeom
    if gtype == t.mjGEOM_BOX:
        m = trimesh.creation.box(extents=2 * size[:3])
    elif gtype == t.mjGEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif gtype == t.mjGEOM_CAPSULE:  # size = (radius, half length of the cylinder part), axis z
        m = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=(16, 16))
    elif gtype == t.mjGEOM_CYLINDER:  # size = (radius, half height), axis z
        m = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif gtype == t.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale(size[:3])
    elif gtype == t.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else PLANE_HALF_SIZE
        hy = size[1] if size[1] > 0 else PLANE_HALF_SIZE
        v = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], np.float32)
        return v, np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    else:
        return None
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)


def _geom_rgba(model, g: int) -> np.ndarray:
    """A geom's colour as MuJoCo picks it: its own rgba if set, else its material's (times the
    mean texel colour when the material has a texture)."""
    rgba = np.array(model.geom_rgba[g], np.float32)
    mat = int(model.geom_matid[g])
    if mat < 0 or not np.allclose(rgba, DEFAULT_RGBA):
        return rgba
    rgba = np.array(model.mat_rgba[mat], np.float32)
    texids = np.atleast_1d(model.mat_texid[mat])
    tex = next((int(i) for i in texids if i >= 0), -1)
    if tex >= 0:
        adr, h, w, c = (int(x) for x in (model.tex_adr[tex], model.tex_height[tex], model.tex_width[tex],
                                         model.tex_nchannel[tex]))  # fmt: skip
        texels = np.asarray(model.tex_data[adr : adr + h * w * c], np.float32).reshape(-1, c)
        rgba[:3] *= texels[:, :3].mean(0) / 255.0
    return rgba


def scene_geoms(model, groups=VISIBLE_GROUPS, sites: bool = True) -> list[SceneGeom]:
    """Every geom (and, with ``sites``, every site) in ``groups`` with alpha > 0, as a mesh."""
    out = []
    for g in range(model.ngeom):
        rgba = _geom_rgba(model, g)
        if int(model.geom_group[g]) not in groups or rgba[3] <= 0:
            continue
        gtype = int(model.geom_type[g])
        if gtype == mujoco.mjtGeom.mjGEOM_MESH:
            mid = int(model.geom_dataid[g])
            va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
            fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
            # Compiled meshes are already expressed in the geom frame (MuJoCo recentres them).
            vf = (
                np.array(model.mesh_vert[va : va + vn], np.float32),
                np.array(model.mesh_face[fa : fa + fn], np.uint32),
            )
        else:
            vf = _primitive(gtype, np.asarray(model.geom_size[g], np.float64))
        if vf is None:  # heightfields, SDFs: not used by MetaWorld
            continue
        name = model.geom(g).name or "unnamed"
        out.append(SceneGeom(f"geom_{g}_{name}", "geom", g, vf[0], vf[1], rgba))
    if sites:
        for s in range(model.nsite):
            rgba = np.array(model.site_rgba[s], np.float32)
            if int(model.site_group[s]) not in groups or rgba[3] <= 0:
                continue
            vf = _primitive(int(model.site_type[s]), np.asarray(model.site_size[s], np.float64))
            if vf is None:
                continue
            name = model.site(s).name or "unnamed"
            out.append(SceneGeom(f"site_{s}_{name}", "site", s, vf[0], vf[1], rgba))
    return out


def scene_poses(model, data, geoms: list[SceneGeom]) -> tuple[np.ndarray, np.ndarray]:
    """World poses of ``geoms`` in the current ``data``: positions (N, 3), rotations (N, 3, 3)."""
    gi = np.array([g.index for g in geoms if g.kind == "geom"], int)
    si = np.array([g.index for g in geoms if g.kind == "site"], int)
    pos = np.concatenate([data.geom_xpos[gi], data.site_xpos[si]]).astype(np.float64)
    mat = np.concatenate([data.geom_xmat[gi], data.site_xmat[si]]).reshape(-1, 3, 3).astype(np.float64)
    return pos, mat


def mat_to_wxyz(mat: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> unit quaternions (N, 4) as w, x, y, z (MuJoCo's order)."""
    out = np.empty((len(mat), 4))
    for i, m in enumerate(mat):
        mujoco.mju_mat2Quat(out[i], np.ascontiguousarray(m, np.float64).reshape(9))
    return out


def camera_pose_cv(model, data, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """A MuJoCo camera's pose in OpenCV convention, matching the (upright) image we store:
    position (3,), rotation (3, 3) whose columns are the image x (right), y (down), z (forward)."""
    cid = model.camera(camera).id
    r = data.cam_xmat[cid].reshape(3, 3)
    flip = np.diag([-1.0, 1.0, -1.0]) if camera in ROTATED_CAMERAS else np.diag([1.0, -1.0, -1.0])
    return np.array(data.cam_xpos[cid], np.float64), r @ flip


def _scene_env(log):
    """The environment whose MuJoCo model the log's simulator states belong to, reset so that
    ``set_sim_state`` reproduces the scene: a MetaWorld task at the log's variation, or the
    composed chain scene (task "chains") with the layout recorded in ``log.meta["layout"]``."""
    if log.task == "chains":
        layout = log.meta.get("layout")
        if not layout:
            raise ValueError("a chain EpisodeLog needs meta['layout'] (ChainEnv.layout) to rebuild its scene")
        env = ChainEnv(render=False)
        env.set_layout(layout)  # fixture positions are model fields, not part of the simulator state
        return env
    if log.variation is None:
        raise ValueError("EpisodeLog has sim_state but no variation: the scene cannot be rebuilt")
    env = MetaWorldEnv(log.task, render=False)
    env.reset(variation=int(log.variation))  # sets variation-specific model fields
    return env


class EpisodeScene:
    """An episode's 3-D scene, precomputed: geom meshes once, their poses and the camera poses at
    every step (L mj_forward calls on the episode's task and variation, or on the chain scene)."""

    def __init__(self, log, static_camera: str | None = None, wrist_camera: str | None = None):
        log.check()
        self.log = log
        # Cameras: as given, else as the log's meta records them, else the env's defaults.
        self.cameras = {
            "static": static_camera or log.meta.get("static_camera", "corner3"),
            "wrist": wrist_camera or log.meta.get("wrist_camera", "gripperPOV"),
        }
        self.geoms: list[SceneGeom] = []
        self.pos = self.wxyz = None  # (L, N, 3), (L, N, 4)
        self.cam_pose: dict[str, list] = {}  # view -> [(position (3,), wxyz (4,))] * L
        self.fovy: dict[str, float] = {}
        self.path = log.ee_path().astype(np.float32)  # (L, 3)
        self.rgba = None  # (L, N, 4) colours, for geoms whose colour changes (the chain scene's lamp)
        self.recoloured = np.zeros(0, int)  # indices into geoms of those geoms
        if not log.sim_state:
            return  # no simulator state: only paths and images (no meshes, no frustum poses)
        env = _scene_env(log)
        try:
            model, data = env.model, env.data
            want = mujoco.mj_stateSize(model, env.SIM_STATE_SPEC)
            if len(log.sim_state[0]) != want:
                raise ValueError(
                    f"sim_state has {len(log.sim_state[0])} values, task {log.task!r} needs {want}: "
                    "the log does not come from this task's MuJoCo model"
                )
            self.geoms = scene_geoms(model)
            gi = np.array([g.index for g in self.geoms if g.kind == "geom"], int)
            poses, rots, raw = [], [], []
            cams = {v: [] for v in self.cameras}
            for s in log.sim_state:
                env.set_sim_state(s)  # mj_setState + mj_forward (ChainEnv also recolours its lamp)
                p, m = scene_poses(model, data, self.geoms)
                poses.append(p)
                rots.append(m)
                raw.append(np.array(model.geom_rgba[gi], np.float32))
                for view, cam in self.cameras.items():
                    cp, cr = camera_pose_cv(model, data, cam)
                    cams[view].append((cp, mat_to_wxyz(cr[None])[0]))
            self.pos = np.stack(poses)
            self.wxyz = np.stack([mat_to_wxyz(m) for m in rots])
            self.cam_pose = cams
            self.fovy = {v: float(np.deg2rad(model.cam_fovy[model.camera(c).id])) for v, c in self.cameras.items()}
            raw = np.stack(raw)  # (L, N_geoms, 4): model.geom_rgba as the simulator set it at each step
            changing = np.flatnonzero(np.ptp(raw, axis=0).max(-1) > 1e-6)  # geoms come first in self.geoms
            if len(changing):
                self.rgba = np.repeat(np.stack([g.rgba for g in self.geoms])[None], len(raw), axis=0)
                self.rgba[:, changing] = raw[:, changing]
                self.recoloured = changing
        finally:
            env.close()

    def __len__(self) -> int:
        return len(self.log)

    def moving(self) -> np.ndarray:
        """Bool (N,): geoms whose pose changes during the episode (only those are re-sent)."""
        if self.pos is None:
            return np.zeros(0, bool)
        return (np.ptp(self.pos, axis=0).max(-1) > 1e-7) | (np.ptp(self.wxyz, axis=0).max(-1) > 1e-7)


def _segments(path: np.ndarray) -> np.ndarray:
    """Polyline (N, 3) -> line segments (max(N-1, 1), 2, 3); one point makes a zero-length one."""
    path = np.asarray(path, np.float32)
    if len(path) < 2:
        return np.stack([path[:1], path[:1]], axis=1)
    return np.stack([path[:-1], path[1:]], axis=1)


class SceneHandles:
    """The viser scene nodes of one EpisodeScene and ``show(t)`` to pose them at step t."""

    def __init__(self, server, scene: EpisodeScene, frustum_scale: float = 0.08):
        self.server, self.scene = server, scene
        log = scene.log
        sc = server.scene
        sc.set_up_direction("+z")
        server.initial_camera.position = (0.95, 0.05, 0.75)  # in front, right of the table
        server.initial_camera.look_at = (0.0, 0.6, 0.1)  # MetaWorld's workspace centre
        self.meshes = []
        for i, g in enumerate(scene.geoms):
            rgb = self._rgb(g.rgba if scene.rgba is None else scene.rgba[0, i])
            self.meshes.append(
                sc.add_mesh_simple(
                    f"/scene/{g.name}",
                    g.vertices,
                    g.faces,
                    color=rgb,
                    opacity=None if g.rgba[3] >= 1 else float(g.rgba[3]),
                    side="front",  # "double" makes viser draw the whole scene washed out
                    position=scene.pos[0, i],
                    wxyz=scene.wxyz[0, i],
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
        self._moving = np.flatnonzero(scene.moving())
        self.executed = sc.add_line_segments(
            "/ee/executed", _segments(scene.path[:1]), colors=EXECUTED_COLOR, thickness=0.008
        )
        self.predicted = sc.add_line_segments(
            "/ee/predicted", _segments(scene.path[:1]), colors=PREDICTED_COLOR, thickness=0.008, visible=False
        )
        self.frustums = {}
        for view in ("static", "wrist"):
            img = getattr(log, view)[0]
            kw = {}
            if scene.cam_pose:
                kw = {"position": scene.cam_pose[view][0][0], "wxyz": scene.cam_pose[view][0][1]}
            self.frustums[view] = sc.add_camera_frustum(
                f"/cameras/{view}",
                fov=scene.fovy.get(view, np.deg2rad(45.0)),
                aspect=img.shape[1] / img.shape[0],
                scale=frustum_scale,
                image=img,
                format="jpeg",
                jpeg_quality=90,
                color=(60, 60, 60),
                thickness=0.002,
                visible=bool(scene.cam_pose),
                **kw,
            )
        self.label = sc.add_label("/label", self._text(0), position=(-0.25, 0.35, 0.35))
        self.t = 0

    def _text(self, t: int) -> str:
        log = self.scene.log
        segments = log.meta.get("segments")
        if segments:  # a chain: the subtask in force at t and how it ended
            k = max(i for i, seg in enumerate(segments) if seg["start"] <= t)
            seg = segments[k]
            ended = t >= seg["start"] + seg["steps"] - 1
            status = seg["outcome"] if ended else "running"
            return (f"chain {log.meta.get('chain', '?')}, subtask {k + 1}/{len(log.meta.get('subtasks', segments))} "
                    f"{seg['subtask']}: '{seg['instruction']}' | step {t}/{len(log) - 1} | {status}")  # fmt: skip
        ok = "success" if log.success[t] else ("succeeded later" if log.succeeded else "no success")
        return f"{log.task}: '{log.instruction}' | step {t}/{len(log) - 1} | {ok}"

    @staticmethod
    def _rgb(rgba: np.ndarray) -> tuple:
        return tuple(int(round(255 * c)) for c in np.clip(rgba[:3], 0, 1))

    def show(self, t: int) -> None:
        """Pose everything as at step t (0 <= t < L)."""
        scene, log = self.scene, self.scene.log
        if not 0 <= t < len(log):
            raise IndexError(f"step {t} is out of range 0..{len(log) - 1}")
        with self.server.atomic():
            for i in self._moving:
                self.meshes[i].position = scene.pos[t, i]
                self.meshes[i].wxyz = scene.wxyz[t, i]
            for i in scene.recoloured:  # a colour the simulator changes (the lamp going on / off)
                self.meshes[i].color = self._rgb(scene.rgba[t, i])
            self.executed.points = _segments(scene.path[: t + 1])
            plan = log.latest(log.predicted_paths, t)
            if plan is not None:
                self.predicted.points = _segments(plan)
                self.predicted.visible = True
            for view, fr in self.frustums.items():
                fr.image = getattr(log, view)[t]
                if scene.cam_pose and view == "wrist":
                    fr.position, fr.wxyz = scene.cam_pose[view][t]
            self.label.text = self._text(t)
        self.t = t


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class Viewer:
    """A running viser server showing one episode: ``.port``, ``.url``, ``.show(t)``, ``.stop()``."""

    def __init__(self, server, handles: SceneHandles, fps: float):
        self.server, self.handles = server, handles
        self._stop = threading.Event()
        n = len(handles.scene)
        gui = server.gui
        log = handles.scene.log
        if log.meta.get("segments"):  # a chain: its subtasks, in order, with their outcomes
            rows = [f"{k + 1}. {seg['subtask']}: {seg['instruction']} ({seg['outcome']}, from step {seg['start']})"
                    for k, seg in enumerate(log.meta["segments"])]  # fmt: skip
            gui.add_markdown(f"**chain {log.meta.get('chain', '?')}**\n\n" + "\n".join(rows))
        else:
            gui.add_markdown(f"**{log.task}**: {log.instruction}")
        self.slider = gui.add_slider("step", min=0, max=max(n - 1, 1), step=1, initial_value=0, disabled=n < 2)
        self.playing = gui.add_checkbox("play", initial_value=False)

        @self.slider.on_update
        def _(_event) -> None:
            handles.show(min(int(self.slider.value), n - 1))

        def play_loop():
            while not self._stop.wait(1.0 / fps):
                if self.playing.value and n > 1:
                    self.slider.value = (int(self.slider.value) + 1) % n

        self._thread = threading.Thread(target=play_loop, name="viser-play", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def show(self, t: int) -> None:
        self.slider.value = t  # moves the slider, whose callback poses the scene

    def stop(self) -> None:
        """Stop the play thread and the server; the port is free when this returns."""
        self._stop.set()
        self._thread.join(timeout=5)
        self.server.stop()


def serve(log, host: str = "127.0.0.1", port: int = 8080, fps: float = 10.0, block: bool = False,
          verbose: bool = False) -> Viewer:  # fmt: skip
    """Serve the episode's 3-D scene at http://host:port (viser takes the next free port if
    ``port`` is busy: read ``Viewer.port``). ``block`` waits for Ctrl-C, then stops."""
    import viser

    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    scene = EpisodeScene(log)
    server = viser.ViserServer(host=host, port=port, verbose=verbose)
    try:
        viewer = Viewer(server, SceneHandles(server, scene), fps)
        viewer.handles.show(0)
    except BaseException:
        server.stop()
        raise
    if block:
        print(f"viser: {log!r} at {viewer.url} (Ctrl-C stops)", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
    return viewer


def export_html(log, path: str | Path, fps: float = 10.0, dark_mode: bool = False) -> Path:
    """Write the episode as one self-contained HTML page (viser's client, inlined, plus the
    recorded scene timeline at ``fps`` steps per second). Opens with no Python process."""
    import viser

    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    path = Path(path)
    scene = EpisodeScene(log)
    # A private server on a free local port: the serializer records the messages it would send.
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its URL banner even when quiet
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        serializer = server.get_scene_serializer()
        handles = SceneHandles(server, scene)
        for t in range(len(scene)):
            handles.show(t)
            serializer.insert_sleep(1.0 / fps)
        html = serializer.as_html(dark_mode=dark_mode)
    finally:
        server.stop()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(path)
    return path
