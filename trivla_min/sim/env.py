"""The simulator layer: MetaWorld v3 tasks as a gymnasium-style env with two camera views.

Observation contract (one step, see docs/CONTRACT.md)::

    obs = {
        "static":      uint8 (H, W, 3)  third-person view, camera ``corner3`` made upright
        "wrist":       uint8 (H, W, 3)  wrist view, camera ``gripperPOV`` (as MuJoCo renders it)
        "state":       float32 (4,)     robot state q_t: hand x, y, z (m) and gripper opening (0..1)
        "instruction": str              the text the caller gave at reset (or the canonical one)
    }
    action: float32 (4,) in [-1, 1]: hand dx, dy, dz (x 1 cm per step) and gripper (-1 open, +1 close)

MetaWorld's 39-float observation also holds object poses and the goal: that is privileged
information and never reaches ``obs``. It is available, explicitly named, through
:meth:`MetaWorldEnv.privileged` for the scripted expert, for captions used in VLM pretraining and
for probes; never for a policy. Goal *markers* drawn in the scene (MetaWorld's coloured sites) are
visible in the images, as in other image-based MetaWorld protocols: for reach or push tasks they
are the only cue where the goal is.

Variations: MetaWorld gives 50 goal/object variations per task (``metaworld.MT1(name, seed)``).
We fix that seed (:data:`VARIATION_SEED`) so the 50 are the same everywhere, and split them:
:data:`TRAIN_VARIATIONS` (0-39) for demonstrations, :data:`EVAL_VARIATIONS` (40-49) held out for
closed-loop evaluation. Ids 50-99 are *fresh* held-out scenes drawn by MetaWorld's own reset,
seeded, and checked disjoint from training (:mod:`trivla_min.sim.scenes`); the evaluation runs
:func:`trivla_min.sim.scenes.eval_scenes`. Physics and rendering are deterministic: the same
variation and the same actions give the same episode, bit for bit.

Rendering: one ``mujoco.Renderer`` per env (several envs sharing gymnasium's ``env.render()``
corrupt each other's images, MetaWorld issue 448), shadows, multisampling and reflections off:
about 7 ms per 64x64 view instead of about 100 ms (``python -m trivla_min.bench render``).
"""

from __future__ import annotations

import atexit
import os
import weakref
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco loads

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from trivla_min.sim.embodiment import (  # noqa: E402
    ROTATED_CAMERAS,
    SAWYER,
    check_views,
)
from trivla_min.sim.language import canonical_instruction
from trivla_min.sim.scenes import scene_task  # noqa: E402
from trivla_min.sim.tasks import DIFFICULTY, canonical_task_name, task_family  # noqa: E402
from trivla_min.sim.variations import (  # noqa: E402  (re-exported: the env's public constants)
    N_SCENES,
    N_VARIATIONS,
    mt1,
    quiet_metaworld,
)


@dataclass
class EnvConfig:
    """How an env renders and runs."""

    image_size: int = 64  # square side of both views; SUPPORTED_IMAGE_SIZES
    static_camera: str = "corner3"  # PAD (VPP's authors) used corner3 + gripperPOV
    wrist_camera: str = "gripperPOV"
    max_steps: int = 500  # MetaWorld truncates at 500 steps
    render: bool = True  # False: state-only episodes (fast, for tests of the physics layer)

    def __post_init__(self):
        check_views(self.image_size, self.static_camera, self.wrist_camera)
        if not 1 <= self.max_steps <= 500:
            raise ValueError(f"max_steps must be in 1..500 (MetaWorld's limit), got {self.max_steps}")


# Renderers still open; closed at interpreter exit before EGL shuts down (no EGL errors).
_OPEN_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_all_renderers():
    for env in list(_OPEN_RENDERERS):
        env.close()


def _register_renderer(env: MetaWorldEnv) -> None:
    global _ATEXIT_REGISTERED
    _OPEN_RENDERERS.add(env)
    if not _ATEXIT_REGISTERED:
        # Registered after mujoco's EGL module has loaded, so (atexit is LIFO) it runs first.
        atexit.register(_close_all_renderers)
        _ATEXIT_REGISTERED = True


class TwoViewObservations:
    """The observation every env here returns: robot state, instruction and the two camera views,
    rendered through :func:`render_camera`. Needs ``_renderer`` (None: no images), ``data``,
    ``config.static_camera`` / ``config.wrist_camera``, ``instruction`` and ``robot_state()``."""

    def render_view(self, camera: str) -> np.ndarray:
        """Render one camera as uint8 (H, W, 3), upright."""
        if self._renderer is None:
            raise RuntimeError("this env was made with render=False")
        return render_camera(self._renderer, self.data, camera)

    def _obs(self, render: bool = True) -> dict:
        obs = {"state": self.robot_state(), "instruction": self.instruction}
        if self._renderer is not None and render:
            obs["static"] = self.render_view(self.config.static_camera)
            obs["wrist"] = self.render_view(self.config.wrist_camera)
        return obs

    # -- simulator state, for exact replay in the viewers ----------------------------------

    SIM_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # qpos, qvel, act, mocap, userdata, ...

    def sim_state(self) -> np.ndarray:
        """Full integration state as float64 (n,)."""
        n = mujoco.mj_stateSize(self.model, self.SIM_STATE_SPEC)
        out = np.empty(n, dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, out, self.SIM_STATE_SPEC)
        return out

    def set_sim_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, np.asarray(state, np.float64), self.SIM_STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    # -- lifetime: one renderer per env, closed once (also at interpreter exit) ----------------

    def _check_open(self):
        if self._closed:
            raise RuntimeError("env is closed")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        _OPEN_RENDERERS.discard(self)
        self._close_simulator()

    def _close_simulator(self) -> None:
        """What a subclass holds beside the renderer (MetaWorld's own env); nothing by default."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MetaWorldEnv(TwoViewObservations):
    """One MetaWorld v3 task with two camera views and proprioceptive state only.

    >>> env = MetaWorldEnv("drawer-open")
    >>> obs, info = env.reset(variation=3, instruction="pull the drawer open")
    >>> obs["static"].shape, obs["state"].shape
    ((64, 64, 3), (4,))
    """

    family = "metaworld"
    embodiment = SAWYER

    def __init__(self, task: str, config: EnvConfig | None = None, **overrides):
        self.task = canonical_task_name(task)
        if task_family(self.task) != self.family:  # pragma: no cover - one family for now
            raise ValueError(f"task {task!r} is not a MetaWorld task")
        self.config = config or EnvConfig(**overrides)
        if config is not None and overrides:
            raise ValueError("give either a config or keyword overrides, not both")
        self.difficulty = DIFFICULTY[self.task]
        quiet_metaworld()
        variations = mt1(self.task)
        self._tasks = variations.train_tasks
        self._env = variations.train_classes[f"{self.task}-v3"]()
        self._env.max_path_length = self.config.max_steps
        self.model = self._env.model
        self.data = self._env.data
        self._renderer = None
        if self.config.render:
            # Must be set before the renderer allocates its buffers.
            self.model.vis.quality.shadowsize = 0
            self.model.vis.quality.offsamples = 0
            s = self.config.image_size
            self._renderer = mujoco.Renderer(self.model, height=s, width=s)
            _register_renderer(self)
        self._expert = None
        self._raw_obs = None
        self.variation: int | None = None
        self.instruction: str = ""
        self.steps = 0
        self._closed = False

    # -- episode ---------------------------------------------------------------------------

    def reset(self, variation: int = 0, seed: int | None = None, instruction: str | None = None):
        """Start an episode in ``variation`` (0..49 MetaWorld's, 50..99 fresh held-out scenes of
        :mod:`trivla_min.sim.scenes`). ``seed`` seeds the env's own generator
        (MetaWorld draws nothing from it once a variation is set; it is kept for the record).
        Returns ``(obs, info)``."""
        self._check_open()
        if not isinstance(variation, (int, np.integer)) or not 0 <= variation < N_SCENES:
            raise ValueError(f"variation must be an int in 0..{N_SCENES - 1}, got {variation!r}")
        if instruction is None:
            instruction = canonical_instruction(self.task)
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
        self.variation = int(variation)
        self.instruction = instruction
        if self.variation < N_VARIATIONS:
            self._env.set_task(self._tasks[self.variation])
        else:
            self._env.set_task(scene_task(self.task, self.variation))
        if seed is not None:
            self._env.seed(int(seed))
        raw, _ = self._env.reset()
        self._raw_obs = raw
        self._expert = None
        self.steps = 0
        info = {"success": False, "variation": self.variation, "task": self.task}
        return self._obs(), info

    def step(self, action, render: bool = True):
        """Apply one action (4 floats in [-1, 1], clipped). Returns gymnasium's 5-tuple;
        ``terminated`` is True on the first step the task succeeds. ``render=False`` leaves the two
        views out of the observation (rendering is most of a step's time, and a policy that does not
        re-plan at this step does not look at them; rendering never changes the simulation)."""
        self._check_open()
        if self._raw_obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (self.embodiment.action_dim,):
            raise ValueError(f"action must have shape ({self.embodiment.action_dim},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has non-finite values: {a}")
        a = np.clip(a, -1.0, 1.0)
        if self.steps >= self.config.max_steps:
            raise RuntimeError(f"episode is over ({self.config.max_steps} steps); call reset()")
        raw, reward, _, truncated, info = self._env.step(a)
        self._raw_obs = raw
        self.steps += 1
        success = bool(info["success"] > 0.5)
        out_info = {"success": success, "reward": float(reward)}
        return self._obs(render), float(reward), success, bool(truncated), out_info

    # -- observations ----------------------------------------------------------------------

    def robot_state(self) -> np.ndarray:
        """q_t: hand position (3) and gripper opening (1). Nothing of objects or goals."""
        return np.asarray(self._raw_obs[:4], dtype=np.float32).copy()

    # -- privileged, never for a policy ----------------------------------------------------

    def privileged(self) -> dict:
        """Simulator truth for the expert, captions and probes: NOT robot state.

        ``raw_obs``: MetaWorld's 39 floats (hand, gripper, object poses, previous frame, goal);
        ``object_pos``: first object's xyz; ``goal_pos``: goal xyz; ``tcp``: gripper centre."""
        raw = np.asarray(self._raw_obs, dtype=np.float64).copy()
        return {
            "raw_obs": raw,
            "object_pos": raw[4:7].copy(),
            "goal_pos": raw[36:39].copy(),
            "tcp": np.asarray(self._env.tcp_center, dtype=np.float64).copy(),
        }

    def expert_action(self) -> np.ndarray:
        """The scripted MetaWorld expert's action for the current state (uses privileged obs)."""
        if self._expert is None:
            from metaworld.policies import ENV_POLICY_MAP

            self._expert = ENV_POLICY_MAP[f"{self.task}-v3"]()
        a = self._expert.get_action(self._raw_obs)
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)

    def expert_lookahead(self, offsets: tuple[int, ...]) -> dict[str, np.ndarray]:
        """PRIVILEGED, for oracle experiments only (trivla_min.experiments.oracle): the two views
        the scripted expert would see ``k`` steps from now, for each k in ``offsets``, as
        {view: uint8 (len(offsets), H, W, 3)}. The simulator is saved, the expert rolled forward
        (views rendered only at the offsets), and everything restored, so the episode goes on
        exactly as if this had not been called. Past the step limit the last frame repeats, as
        ``DemoWindows`` clamps a demonstration's future at its end."""
        self._check_open()
        if self._raw_obs is None:
            raise RuntimeError("call reset() before expert_lookahead()")
        if not offsets or min(offsets) < 1 or list(offsets) != sorted(set(offsets)):
            raise ValueError(f"offsets must be increasing positive step counts, got {offsets}")
        env = self._env
        spec = self.SIM_STATE_SPEC | mujoco.mjtState.mjSTATE_WARMSTART  # the solver's warm start too: bit-exact
        state = np.empty(mujoco.mj_stateSize(self.model, spec), dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, state, spec)
        warm = np.empty(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_WARMSTART), dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, warm, mujoco.mjtState.mjSTATE_WARMSTART)
        stable = None if env._last_stable_obs is None else env._last_stable_obs.copy()
        saved = (state, self._raw_obs.copy(), self.steps, env.curr_path_length, env._prev_obs.copy(), stable,
                 env._did_see_sim_exception)  # fmt: skip
        views = (self.config.static_camera, self.config.wrist_camera)
        frames: dict[str, list[np.ndarray]] = {v: [] for v in views}
        try:
            step, last = self.steps, None
            for k in range(1, max(offsets) + 1):
                if step < self.config.max_steps:
                    self._raw_obs, *_ = env.step(self.expert_action())
                    step, last = step + 1, None
                if k in offsets:
                    last = last or {v: self.render_view(v) for v in views}
                    for v in views:
                        frames[v].append(last[v])
        finally:
            state, self._raw_obs, self.steps, env.curr_path_length, env._prev_obs, env._last_stable_obs, \
                env._did_see_sim_exception = saved  # fmt: skip
            mujoco.mj_setState(self.model, self.data, state, spec)
            mujoco.mj_forward(self.model, self.data)  # positions for whatever reads them before the next step
            mujoco.mj_setState(self.model, self.data, warm, mujoco.mjtState.mjSTATE_WARMSTART)  # mj_forward moved it
        return {name: np.stack(frames[cam]) for name, cam in zip(("static", "wrist"), views)}

    # -- lifetime --------------------------------------------------------------------------

    def _close_simulator(self) -> None:
        self._env.close()

    def __repr__(self) -> str:
        return (
            f"MetaWorldEnv({self.task!r}, image_size={self.config.image_size}, "
            f"static={self.config.static_camera!r}, wrist={self.config.wrist_camera!r})"
        )


ENV_CLASSES = {"metaworld": MetaWorldEnv}


def render_camera(renderer, data, camera: str) -> np.ndarray:
    """One camera through a fast-settings renderer as uint8 (H, W, 3), upright (the corner cameras
    come out rotated 180 degrees), reflections off: the one render path of every env here."""
    renderer.update_scene(data, camera=camera)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    img = renderer.render()
    if camera in ROTATED_CAMERAS:
        img = img[::-1, ::-1]
    return np.ascontiguousarray(img)


def make_env(task: str, **kwargs) -> MetaWorldEnv:
    """Build the env of a task's family (only MetaWorld today)."""
    return ENV_CLASSES[task_family(task)](task, **kwargs)


def camera_pixel(model, data, camera: str, points: np.ndarray, image_size: int) -> np.ndarray:
    """Project world points (N, 3) into pixel coordinates (N, 2) as (column, row) of the image
    that :meth:`MetaWorldEnv.render_view` returns (upright turn included). Pinhole model of
    MuJoCo's camera: it looks along its -z axis, x to the right, y up."""
    cam = model.camera(camera)
    pos = data.cam_xpos[cam.id]
    mat = data.cam_xmat[cam.id].reshape(3, 3)
    p = (np.asarray(points, np.float64).reshape(-1, 3) - pos) @ mat  # camera frame
    f = 0.5 * image_size / np.tan(np.deg2rad(model.cam_fovy[cam.id]) / 2)
    col = image_size / 2 + f * p[:, 0] / -p[:, 2]
    row = image_size / 2 - f * p[:, 1] / -p[:, 2]
    if camera in ROTATED_CAMERAS:
        col, row = image_size - col, image_size - row
    return np.stack([col, row], axis=1)
