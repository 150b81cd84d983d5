"""One episode, as the viewers see it: a viewer-neutral, in-memory record.

An episode of length L is the sequence of what the robot saw and did::

    step t = 0 .. L-1:
        o_t = (s_t^static, s_t^wrist)  uint8 (H, W, 3) each, upright, as MetaWorldEnv returns them
        q_t                            float32 (4,)  hand x, y, z (m) and gripper opening
        a_t                            float32 (4,)  action taken after observing o_t, in [-1, 1]
        sim_t                          float64 (S,)  MuJoCo integration state at t (optional;
                                                     the 3-D scene of viz.viser_app needs it)
        success_t                      bool          MetaWorld success after a_t
      optional, only at the steps where the policy produced them:
        chunk_t    float32 (H, 4)      the predicted action chunk a_{t..t+H-1} (H = 10)
        path_t     float32 (H+1, 3)    that chunk as an end-effector path (chunk_to_ee_path)
        feature_t  uint8 (h, w, 3)     System 3's one-step features F_p as an RGB image (PCA)
        frames_t   {view: uint8 (T, H, W, 3)}  System 3's full-denoising video prediction

This is the same convention as the demonstration format (trivla_min.data.dataset): L observations
and L actions, the observation after the last action is not stored.

Two ways to build one:

* ``EpisodeLog.from_dataset(DemoDataset(root), episode)``: a recorded demonstration.
* step by step, from an evaluation loop (this is the API ``trivla_min.experiments.evaluate`` calls)::

      log = EpisodeLog(task=env.task, instruction=instr, variation=v, source="eval")
      obs, info = env.reset(variation=v, instruction=instr)
      for t in range(max_steps):
          chunk = policy(obs) if t % replan == 0 else None          # (H, 4) or None
          action = ...                                               # (4,)
          sim = env.sim_state()              # BEFORE env.step: the state o_t was rendered in
          next_obs, _, success, truncated, info = env.step(action)
          log.append(obs, action, success=success, sim_state=sim,
                     chunk=chunk,                                    # optional
                     features=f_p,          # optional raw (C, h, w) or (T, C, h, w) features
                     predicted_frames={"static": video})             # optional (T, H, W, 3)
          obs = next_obs
          if success or truncated:
              break
      viz.rerun_log.record_rrd(log, "episode.rrd"); viz.viser_app.export_html(log, "episode.html")

  ``append`` takes the observation dict of :class:`trivla_min.sim.env.MetaWorldEnv` (keys
  ``static``, ``wrist``, ``state``) or the three arrays as keywords; ``chunk`` is converted to
  an end-effector path from ``state[:3]`` with :func:`chunk_to_ee_path` (give ``predicted_path``
  instead if you have one), raw ``features`` are turned into an RGB image by a PCA that is fitted
  on the first features of the episode and then kept, so colours mean the same along the
  episode (give ``feature_image`` instead if you made one). Everything is copied.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from pathlib import Path

import numpy as np

# MetaWorld's SawyerXYZEnv.set_xyz_action: mocap target += clip(a[:3], -1, 1) * action_scale,
# then clipped to the mocap box; action_scale = 1/100 m for every v3 task.
ACTION_SCALE = 0.01


def chunk_to_ee_path(
    state_xyz: np.ndarray,
    actions: np.ndarray,
    action_scale: float = ACTION_SCALE,
    low: np.ndarray | None = None,
    high: np.ndarray | None = None,
) -> np.ndarray:
    """The end-effector path an action chunk commands: p_0 = q_t[:3], p_{k+1} = p_k + c * a_k.

    ``p_k = clip(state_xyz + action_scale * sum_{j<k} clip(a_j[:3], -1, 1), low, high)``, shape
    (H+1, 3) for ``actions`` (H, 3 or 4). This is the *commanded* path (MetaWorld moves a mocap
    target by these deltas); the real hand follows the target through a weld constraint and
    trails it: at full speed (1 cm per step) by about 3 cm after 10 steps, and the target itself
    starts where the previous actions left it, not exactly at the hand. Use it to see what a
    chunk intends, not as a forecast to the millimetre.
    """
    p0 = np.asarray(state_xyz, dtype=np.float64).reshape(-1)
    a = np.asarray(actions, dtype=np.float64)
    if p0.shape != (3,):
        raise ValueError(f"state_xyz must have 3 values (hand x, y, z), got shape {p0.shape}")
    if a.ndim != 2 or a.shape[1] < 3:
        raise ValueError(f"actions must have shape (H, 3) or (H, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("actions contain non-finite values")
    steps = np.clip(a[:, :3], -1.0, 1.0) * action_scale  # (H, 3)
    path = p0 + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)], axis=0)  # (H+1, 3)
    if low is not None or high is not None:
        path = np.clip(path, low if low is not None else -np.inf, high if high is not None else np.inf)
    return path.astype(np.float32)


class FeaturePCA:
    """Feature maps (C, h, w) -> RGB (h, w, 3) uint8 by projecting C channels on 3 principal axes.

    The axes (and the colour range) are fitted on the first call and then kept, so that a colour
    means the same direction in feature space at every step. A (T, C, h, w) input (one map per
    predicted frame) becomes the T maps side by side, (h, T*w, 3).
    """

    def __init__(self):
        self.mean: np.ndarray | None = None  # (C,)
        self.axes: np.ndarray | None = None  # (C, 3)
        self.lo: np.ndarray | None = None  # (3,) 1st percentile of the projection
        self.hi: np.ndarray | None = None  # (3,) 99th percentile

    def __call__(self, features) -> np.ndarray:
        f = np.asarray(features, dtype=np.float32)
        if f.ndim == 3:
            f = f[None]  # (1, C, h, w)
        if f.ndim != 4:
            raise ValueError(f"features must have shape (C, h, w) or (T, C, h, w), got {f.shape}")
        t, c, h, w = f.shape
        x = f.transpose(0, 2, 3, 1).reshape(-1, c)  # (T*h*w, C)
        if self.axes is None:
            self.mean = x.mean(0)
            xc = x - self.mean
            _, _, vt = np.linalg.svd(xc, full_matrices=False)
            axes = np.zeros((c, 3), np.float32)
            k = min(3, vt.shape[0])
            axes[:, :k] = vt[:k].T
            # SVD signs are arbitrary: make each axis' largest loading positive (reproducible).
            signs = np.sign(axes[np.abs(axes).argmax(0), np.arange(3)])
            self.axes = axes * np.where(signs == 0, 1, signs)
            y = xc @ self.axes
            self.lo, self.hi = np.percentile(y, 1, axis=0), np.percentile(y, 99, axis=0)
        elif x.shape[1] != self.axes.shape[0]:
            raise ValueError(f"features have {x.shape[1]} channels, the PCA was fitted on {self.axes.shape[0]}")
        y = (x - self.mean) @ self.axes  # (T*h*w, 3)
        y = np.clip((y - self.lo) / np.maximum(self.hi - self.lo, 1e-8), 0, 1)
        img = (y.reshape(t, h, w, 3) * 255).round().astype(np.uint8)  # (T, h, w, 3)
        return np.ascontiguousarray(img.transpose(1, 0, 2, 3).reshape(h, t * w, 3))


def _image(x, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:  # (3, H, W) -> (H, W, 3)
        a = a.transpose(1, 2, 0)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name} must be a uint8 image (H, W, 3), got dtype {a.dtype} shape {a.shape}")
    return np.ascontiguousarray(a)


def _observation(obs: dict | None, static, wrist, state) -> tuple:
    """(static, wrist, state): those given, the rest taken from the observation dict ``obs``."""
    if obs is not None:
        static = obs["static"] if static is None else static
        wrist = obs["wrist"] if wrist is None else wrist
        state = obs["state"] if state is None else state
    return static, wrist, state


def _video(v, view) -> np.ndarray:
    """A copy of predicted frames as uint8 (T, H, W, 3), from (T, H, W, 3), (T, 3, H, W) or (1, T, ...)."""
    v = np.asarray(v)
    if v.ndim == 5 and v.shape[0] == 1:
        v = v[0]
    if v.ndim == 4 and v.shape[1] == 3 and v.shape[-1] != 3:  # (T, 3, H, W)
        v = v.transpose(0, 2, 3, 1)
    if v.dtype != np.uint8 or v.ndim != 4 or v.shape[-1] != 3:
        raise ValueError(f"predicted_frames[{view!r}] must be uint8 (T, H, W, 3), got {v.dtype} {v.shape}")
    return np.ascontiguousarray(v).copy()


@dataclass
class EpisodeLog:
    """A viewer-neutral record of one episode (see the module docstring for the contract)."""

    task: str
    instruction: str
    variation: int | None = None  # MetaWorld variation 0..49 (needed to rebuild the 3-D scene)
    source: str = "eval"  # "dataset" or "eval": where the episode came from
    meta: dict = field(default_factory=dict)  # free-form: checkpoint, seed, dataset path, cameras
    # (meta "static_camera" / "wrist_camera": the MuJoCo cameras of the views; default corner3 /
    # gripperPOV, trivla_min.sim.env's defaults; viz.viser_app places the frustums there)
    static: list = field(default_factory=list)  # [uint8 (H, W, 3)] * L
    wrist: list = field(default_factory=list)  # [uint8 (H, W, 3)] * L
    state: list = field(default_factory=list)  # [float32 (4,)] * L
    action: list = field(default_factory=list)  # [float32 (4,)] * L
    success: list = field(default_factory=list)  # [bool] * L
    sim_state: list = field(default_factory=list)  # [float64 (S,)] * L, or empty
    chunks: dict = field(default_factory=dict)  # step -> float32 (H, 4) predicted actions
    predicted_paths: dict = field(default_factory=dict)  # step -> float32 (H+1, 3) EE path
    feature_images: dict = field(default_factory=dict)  # step -> uint8 (h, w, 3)
    predicted_frames: dict = field(default_factory=dict)  # step -> {view: uint8 (T, H, W, 3)}

    def __post_init__(self):
        self._pca = FeaturePCA()

    # -- building ---------------------------------------------------------------------------

    def append(
        self,
        obs: dict | None = None,
        action=None,
        *,
        success: bool = False,
        sim_state=None,
        static=None,
        wrist=None,
        state=None,
        chunk=None,
        predicted_path=None,
        features=None,
        feature_image=None,
        predicted_frames: dict | None = None,
    ) -> int:
        """Record step t = len(self): observation o_t, state q_t, action a_t and what followed.

        ``obs``: MetaWorldEnv's observation dict (or give ``static``, ``wrist``, ``state``).
        ``action`` (4,): the action executed after o_t. ``success``: env success after it.
        ``sim_state`` (S,): ``env.sim_state()`` taken *before* ``env.step``. Optional extras:
        ``chunk`` (H, 4) the action chunk predicted at t, ``predicted_path`` (H+1, 3),
        ``features`` raw (C, h, w) / (T, C, h, w) or ``feature_image`` uint8 (h, w, 3), and
        ``predicted_frames`` {"static"|"wrist": uint8 (T, H, W, 3)}. Returns t.
        """
        static, wrist, state = _observation(obs, static, wrist, state)
        if static is None or wrist is None or state is None or action is None:
            raise ValueError("append needs static, wrist, state (or an obs dict) and action")
        t = len(self.static)
        s = np.asarray(state, dtype=np.float32).reshape(-1)
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        self._check_step(t, s, a, sim_state)
        self.static.append(_image(static, "static").copy())
        self.wrist.append(_image(wrist, "wrist").copy())
        self.state.append(s.copy())
        self.action.append(a.copy())
        self.success.append(bool(success))
        if sim_state is not None:
            self.sim_state.append(np.array(sim_state, dtype=np.float64).reshape(-1))
        self._add_plan(t, s, chunk, predicted_path)
        if features is not None and feature_image is None:
            feature_image = self._pca(features)
        if feature_image is not None:
            self.feature_images[t] = _image(feature_image, "feature_image").copy()
        if predicted_frames:
            self.predicted_frames[t] = {str(view): _video(v, view) for view, v in predicted_frames.items()}
        return t

    def _check_step(self, t: int, s: np.ndarray, a: np.ndarray, sim_state) -> None:
        """Raise ValueError unless step t's state, action and sim_state fit the earlier steps."""
        if s.shape[0] < 3:
            raise ValueError(f"state must start with hand x, y, z; got shape {s.shape}")
        if self.state and s.shape != self.state[0].shape:
            raise ValueError(f"state at step {t} has shape {s.shape}, earlier steps {self.state[0].shape}")
        if self.action and a.shape != self.action[0].shape:
            raise ValueError(f"action at step {t} has shape {a.shape}, earlier steps {self.action[0].shape}")
        if sim_state is None and self.sim_state:
            raise ValueError(f"step {t} has no sim_state but earlier steps do: give all or none")
        if sim_state is not None and t > 0 and not self.sim_state:
            raise ValueError(f"step {t} has a sim_state but earlier steps do not: give all or none")

    def _add_plan(self, t: int, s: np.ndarray, chunk, predicted_path) -> None:
        """Record the chunk predicted at step t and its end-effector path (from state ``s`` if not given)."""
        if chunk is not None:
            c = np.array(chunk, dtype=np.float32)
            self.chunks[t] = c
            if predicted_path is None:
                predicted_path = chunk_to_ee_path(s[:3], c)
        if predicted_path is not None:
            p = np.array(predicted_path, dtype=np.float32)
            if p.ndim != 2 or p.shape[1] != 3:
                raise ValueError(f"predicted_path must have shape (H+1, 3), got {p.shape}")
            self.predicted_paths[t] = p

    @classmethod
    def from_dataset(cls, data, episode: int) -> EpisodeLog:
        """The ``episode``-th episode (an index into ``data.episodes``) of a DemoDataset."""
        if not 0 <= episode < len(data):
            raise IndexError(f"episode {episode} is out of range: the dataset has {len(data)} episodes")
        rec = data.episodes[episode]
        log = cls(
            task=rec["task"],
            instruction=rec["instruction"],
            variation=int(rec["variation"]),
            source="dataset",
            meta={
                "dataset": str(data.root),
                "episode": episode,
                "path": rec["path"],
                "seed": rec.get("seed"),
                "static_camera": data.spec.get("static_camera", "corner3"),
                "wrist_camera": data.spec.get("wrist_camera", "gripperPOV"),
            },
        )
        if rec["task"] == "chains":  # a chain segment (data_tools.make_chain_demos): the composed scene's layout
            seg = json.loads((Path(data.root) / rec["path"] / "episode.json").read_text(encoding="utf-8"))
            log.meta.update({k: seg[k] for k in ("layout", "subtask", "chain", "position", "scene_seed") if k in seg})
        arrays = {name: np.asarray(data.array(episode, name)) for name in ("static", "wrist", "state", "action")}
        success = np.asarray(data.array(episode, "success"))
        sim = np.asarray(data.array(episode, "sim_state"))
        for t in range(len(arrays["action"])):
            log.append(
                static=arrays["static"][t],
                wrist=arrays["wrist"][t],
                state=arrays["state"][t],
                action=arrays["action"][t],
                success=bool(success[t]),
                sim_state=sim[t],
            )
        return log

    # -- reading ----------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.static)

    @property
    def succeeded(self) -> bool:
        return any(self.success)

    @property
    def first_success(self) -> int | None:
        """The first step whose action led to success, or None."""
        return next((t for t, s in enumerate(self.success) if s), None)

    def ee_path(self) -> np.ndarray:
        """The executed end-effector path q_{0..L-1}[:3], float32 (L, 3)."""
        if not self.state:
            return np.zeros((0, 3), np.float32)
        return np.stack(self.state)[:, :3]

    def latest(self, table: dict, t: int):
        """The entry of ``table`` (chunks, predicted_paths, ...) at the last step <= t, or None:
        a chunk predicted at step 10 is the plan shown until the next one."""
        keys = [k for k in table if k <= t]
        return table[max(keys)] if keys else None

    def check(self) -> None:
        """Raise ValueError if the per-step lists disagree in length (a half-built log)."""
        n = len(self.static)
        for name in ("wrist", "state", "action", "success"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"EpisodeLog: {name} has {len(getattr(self, name))} steps, static has {n}")
        if self.sim_state and len(self.sim_state) != n:
            raise ValueError(f"EpisodeLog: sim_state has {len(self.sim_state)} steps, static has {n}")
        if n == 0:
            raise ValueError("EpisodeLog is empty: append at least one step")

    def __repr__(self) -> str:
        return (
            f"EpisodeLog(task={self.task!r}, steps={len(self)}, success={self.succeeded}, "
            f"chunks={len(self.chunks)}, source={self.source!r})"
        )
