"""One MuJoCo scene holding five MetaWorld fixtures, for CALVIN-style chains of subtasks.

Layout (metres, world frame; the robot base is at the origin, +y away from it, +x to its right)::

    fixture   MetaWorld file (wrapper body)               nominal position      symbolic values
    window    sawyer_window_horizontal.xml (window)       (-0.22, 0.86, 0.202)  open / closed / ajar
    drawer    sawyer_drawer.xml (drawer)                  ( 0.17, 0.87, 0.0)    open / closed / ajar
    button    sawyer_button_press_topdown.xml (box)       ( 0.47, 0.72, 0.115)  light on / off (lamp)
    faucet    sawyer_faucet.xml (faucetBase)              (-0.32, 0.58, 0.0)    left / right / middle
    puck      sawyer_pick_place_v3.xml (obj, the base)    slots (-0.10, 0.45) and (0.05, 0.45): left / right / none

Every fixture is loaded with ``mujoco.MjSpec`` from its own MetaWorld task file and attached to
the pick-place scene (arm, cameras, puck) under a name prefix (``drawer/goal_slidey``,
``faucet/knob_Joint_1``): the task files cannot be included together: they repeat body, joint and asset names.
Each reset moves every fixture by a seeded jitter of at most :data:`JITTER` in x and y (moved, not
rotated: MetaWorld's experts work in world axes) and sets every fixture's symbolic value.

The button toggles a lamp (a sphere behind the button box, yellow when on, grey when off) on each
press: the light and the press latch live in ``data.userdata`` so :meth:`ChainEnv.sim_state` holds
them and a replay is exact. Symbolic values are read from the simulator with margins (labels) and
stricter thresholds for a subtask's success (:data:`SUCCESS`), so a fixture left at the edge of a
label does not flicker; see docs/CHAINS.md.

Observations are those of :class:`trivla_min.sim.env.MetaWorldEnv`: two views rendered with shadows,
multisampling and reflections off, and the robot state (hand xyz, gripper opening) only.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from functools import lru_cache

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from trivla_min.sim.chain_layout import (  # noqa: E402
    ACTION_SCALE,
    BUTTON_PRESSED,
    BUTTON_RELEASED,
    FIXTURES,
    FRAME_SKIP,
    HAND_START_HIGH,
    HAND_START_LOW,
    INITIAL,
    JOINTS,
    LABELS,
    LAMP_OFF,
    LAMP_OFFSET,
    LAMP_ON,
    MOCAP_HIGH,
    MOCAP_LOW,
    PARTS,
    PUCK_Z,
    SLOTS,
    SUCCESS,
    sample_initial,
    sample_layout,
)
from trivla_min.sim.chain_tasks import adapter_obs, expert_for  # noqa: E402
from trivla_min.sim.embodiment import SAWYER, check_views  # noqa: E402
from trivla_min.sim.env import TwoViewObservations, _register_renderer  # noqa: E402

U_LIGHT, U_LATCH = 0, 1  # data.userdata slots: the lamp's state and the button's press latch


def _test(value: float, rule) -> bool:
    op, arg = rule
    if op == "ge":
        return value >= arg
    if op == "le":
        return value <= arg
    if op == "in":
        return arg[0] <= value <= arg[1]
    raise ValueError(f"unknown rule {rule!r}")


@lru_cache(maxsize=1)
def _base_model() -> mujoco.MjModel:
    """The composed scene, compiled once per process (about 2 s); envs get copies."""
    from metaworld.asset_path_utils import full_V3_path_for

    spec = mujoco.MjSpec.from_file(full_V3_path_for("sawyer_xyz/sawyer_pick_place_v3.xml"))
    spec.site("goal").rgba = [0, 0, 0, 0]  # pick-place's own goal marker: unused here
    for prefix, (path, body, pos) in PARTS.items():
        child = mujoco.MjSpec.from_file(full_V3_path_for(path))
        # only the wrapper body's subtree is attached: the task's own goal sites stay behind
        frame = spec.worldbody.add_frame(pos=list(pos))
        b = child.body(body)
        b.pos = [0, 0, 0]
        frame.attach_body(b, prefix + "/", "")
    lamp = spec.worldbody.add_body(name="lamp", pos=list(np.add(PARTS["button"][2], LAMP_OFFSET)))
    lamp.add_geom(name="lamp_bulb", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.03, 0, 0], pos=[0, 0, 0.08],
                  rgba=list(LAMP_OFF), contype=0, conaffinity=0)  # fmt: skip
    lamp.add_geom(name="lamp_post", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.008, 0.04, 0], pos=[0, 0, 0.04],
                  rgba=[0.15, 0.15, 0.15, 1], contype=0, conaffinity=0)  # fmt: skip
    for name in SLOTS:
        spec.worldbody.add_geom(name=f"slot_{name}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.035, 0.0005, 0],
                                pos=[0, 0, 0.0005], rgba=[0.2, 0.4, 0.9, 1], contype=0, conaffinity=0)  # fmt: skip
    puck = spec.geom("objGeom")  # rolling friction too (condim 6): a tipped puck must not roll away
    puck.condim, puck.friction = 6, [1.0, 0.1, 0.002]
    spec.nuserdata = 2
    model = spec.compile()
    for i in range(model.neq):  # MetaWorld's reset_mocap_welds: else the hand does not follow
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_data[i] = [0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 5]
    return model


@dataclass
class ChainConfig:
    """How a chain env renders and runs (same views and settings as trivla_min.sim.env.EnvConfig)."""

    image_size: int = 64  # SUPPORTED_IMAGE_SIZES
    static_camera: str = "corner3"
    wrist_camera: str = "gripperPOV"
    render: bool = True  # False: state only (expert statistics, tests of the physics)
    settle_steps: int = 30  # steps of hand motion to the start pose at reset

    def __post_init__(self):
        check_views(self.image_size, self.static_camera, self.wrist_camera)


class ChainEnv(TwoViewObservations):
    """The composed scene with two camera views and proprioceptive state only.

    >>> env = ChainEnv()
    >>> obs, info = env.reset(seed=3, instruction="open the drawer")
    >>> obs["static"].shape, obs["state"].shape, sorted(info["symbolic"])
    ((64, 64, 3), (4,), ['drawer', 'faucet', 'light', 'puck', 'window'])
    """

    family = "chains"
    embodiment = SAWYER

    def __init__(self, config: ChainConfig | None = None, **overrides):
        if config is not None and overrides:
            raise ValueError("give either a config or keyword overrides, not both")
        self.config = config or ChainConfig(**overrides)
        self.model = copy.copy(_base_model())
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = {f: int(m.jnt_qposadr[m.joint(j).id]) for f, j in JOINTS.items()}
        self._qadr["button"] = int(m.jnt_qposadr[m.joint("button/btnbox_joint").id])
        self._qadr["puck"] = int(m.jnt_qposadr[m.joint("objjoint").id])
        self._vadr_puck = int(m.jnt_dofadr[m.joint("objjoint").id])
        self._body = {p: m.body(f"{p}/{b}").id for p, (_, b, _) in PARTS.items()}
        self._lamp_body, self._lamp_geom = m.body("lamp").id, m.geom("lamp_bulb").id
        self._slot_geom = {n: m.geom(f"slot_{n}").id for n in SLOTS}
        self._mocap = int(m.body_mocapid[m.body("mocap").id])
        self._puck_body = m.body("obj").id
        self._finger_bodies = {m.body(b).id for b in ("hand", "rightclaw", "rightpad", "leftclaw", "leftpad")}
        self._renderer = None
        if self.config.render:
            m.vis.quality.shadowsize = 0  # before the renderer allocates its buffers
            m.vis.quality.offsamples = 0
            s = self.config.image_size
            self._renderer = mujoco.Renderer(m, height=s, width=s)
            _register_renderer(self)
        self.layout: dict = {}
        self.initial: dict = {}
        self.instruction = ""
        self.subtask: str | None = None
        self._subtask_token = object()
        self.steps = 0
        self._closed = False
        self._started = False

    # -- scene ------------------------------------------------------------------------------

    def set_layout(self, layout: dict) -> None:
        """Move the fixtures and slots (model edits; they persist until the next layout)."""
        m = self.model
        for prefix, bid in self._body.items():
            m.body_pos[bid] = layout[prefix]
        m.body_pos[self._lamp_body] = np.add(layout["button"], LAMP_OFFSET)
        for name, gid in self._slot_geom.items():
            m.geom_pos[gid][:2] = layout[f"slot_{name}"]
        self.layout = {k: list(v) for k, v in layout.items()}

    def reset(self, seed: int = 0, initial: dict | None = None, layout: dict | None = None,
              instruction: str = "", hand: np.ndarray | None = None):  # fmt: skip
        """Start a scene from ``seed``: jittered layout, symbolic initial state (``initial``, or
        sampled), hand start. Returns ``(obs, info)``; ``info["symbolic"]`` is read back from the
        simulator and equals ``initial``."""
        self._check_open()
        rng = np.random.default_rng(seed)
        layout = layout if layout is not None else sample_layout(rng)
        initial = dict(initial) if initial is not None else sample_initial(rng)
        unknown = {f: v for f, v in initial.items() if f not in INITIAL or v not in INITIAL[f]}
        if unknown or set(initial) != set(FIXTURES):
            raise ValueError(f"initial state must give one of {INITIAL} for each fixture, got {initial}")
        self.set_layout(layout)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for f in ("drawer", "window", "faucet"):
            lo, hi = INITIAL[f][initial[f]]
            d.qpos[self._qadr[f]] = rng.uniform(lo, hi)
        d.userdata[U_LIGHT] = 1.0 if initial["light"] == "on" else 0.0
        d.userdata[U_LATCH] = 0.0
        a = self._qadr["puck"]
        d.qpos[a : a + 3] = [*self.layout[f"slot_{initial['puck']}"], PUCK_Z]
        d.qpos[a + 3 : a + 7] = [1, 0, 0, 0]
        hand = np.asarray(hand, float) if hand is not None else rng.uniform(HAND_START_LOW, HAND_START_HIGH)
        d.mocap_pos[self._mocap] = hand
        d.mocap_quat[self._mocap] = [1, 0, 1, 0]
        mujoco.mj_forward(m, d)
        for _ in range(self.config.settle_steps):
            d.ctrl[:] = [-1, 1]
            mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        mujoco.mj_forward(m, d)
        self._sync_lamp()
        self.initial, self.steps = initial, 0
        self.set_instruction(instruction, None)
        self._started = True
        sym = self.symbolic()
        if sym != initial:  # a layout or settle bug, never a sampled state
            raise RuntimeError(f"scene seed {seed}: reset reached {sym}, asked {initial}")
        return self._obs(), {"symbolic": sym, "layout": self.layout, "seed": seed}

    def set_instruction(self, instruction: str, subtask: str | None = None) -> None:
        """The instruction the next observations carry (and, for the expert, its subtask: each
        call starts a fresh expert, even for the same subtask)."""
        self.instruction, self.subtask = instruction, subtask
        self._subtask_token = object()

    def step(self, action):
        """Apply one action (4 floats in [-1, 1], clipped): mocap += 1 cm x a[:3], fingers a[3].
        Returns ``(obs, 0.0, False, False, info)``; success is judged by trivla_min.sim.chain_tasks."""
        self._check_open()
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has non-finite values: {a}")
        a = np.clip(a, -1.0, 1.0)
        d = self.data
        d.mocap_pos[self._mocap] = np.clip(d.mocap_pos[self._mocap] + a[:3] * ACTION_SCALE, MOCAP_LOW, MOCAP_HIGH)
        d.mocap_quat[self._mocap] = [1, 0, 1, 0]
        d.ctrl[:] = [a[3], -a[3]]
        mujoco.mj_step(self.model, d, nstep=FRAME_SKIP)
        mujoco.mj_forward(self.model, d)
        self._update_button()
        self.steps += 1
        return self._obs(), 0.0, False, False, {"symbolic": self.symbolic()}

    def _update_button(self) -> None:
        d = self.data
        depth = self.button_depth()
        if depth <= BUTTON_PRESSED and d.userdata[U_LATCH] < 0.5:
            d.userdata[U_LIGHT] = 1.0 - d.userdata[U_LIGHT]
            d.userdata[U_LATCH] = 1.0
            self._sync_lamp()
        elif depth > BUTTON_RELEASED:
            d.userdata[U_LATCH] = 0.0

    def _sync_lamp(self) -> None:
        self.model.geom_rgba[self._lamp_geom] = LAMP_ON if self.data.userdata[U_LIGHT] > 0.5 else LAMP_OFF

    # -- reading the scene ----------------------------------------------------------------

    def values(self) -> dict:
        """Continuous fixture values: drawer/window/faucet joint, light 0/1, puck xyz."""
        d = self.data
        a = self._qadr["puck"]
        return {
            "drawer": float(d.qpos[self._qadr["drawer"]]),
            "window": float(d.qpos[self._qadr["window"]]),
            "faucet": float(d.qpos[self._qadr["faucet"]]),
            "light": float(d.userdata[U_LIGHT]),
            "puck": d.qpos[a : a + 3].copy(),
        }

    def button_depth(self) -> float:
        """MetaWorld's button-press-topdown distance: |button z + 0.193 - hole z|."""
        btn = self.data.body("button/button").xpos[2] + 0.193
        return float(abs(self.data.site("button/hole").xpos[2] - btn))

    def puck_upright(self) -> bool:
        """Does the puck stand on its base (axis within about 25 degrees of vertical)?"""
        w, x, y, z = self.data.qpos[self._qadr["puck"] + 3 : self._qadr["puck"] + 7]
        return bool(1 - 2 * (x * x + y * y) >= 0.9)  # z component of the puck's axis

    def puck_touched(self) -> bool:
        """Is any part of the gripper in contact with the puck?"""
        d = self.data
        for i in range(d.ncon):
            b1, b2 = self.model.geom_bodyid[d.contact[i].geom1], self.model.geom_bodyid[d.contact[i].geom2]
            if (b1 == self._puck_body and b2 in self._finger_bodies) or (
                b2 == self._puck_body and b1 in self._finger_bodies
            ):
                return True
        return False

    def _slot_dist(self, puck: np.ndarray, slot: str) -> float:
        return float(np.linalg.norm(puck[:2] - np.asarray(self.layout[f"slot_{slot}"])))

    def check(self, fixture: str, value: str, strict: bool = False) -> bool:
        """Does ``fixture`` hold ``value``? ``strict``: the success threshold, not the label's."""
        v = self.values()
        if fixture == "light":
            return (v["light"] > 0.5) == (value == "on")
        rule = (SUCCESS if strict else LABELS)[fixture][value]
        if fixture == "puck":  # strict: resting in the slot, let go of (label: near it, low)
            p = v["puck"]
            if strict:
                return bool(self._slot_dist(p, value) <= rule[1] and p[2] <= 0.03 and self.puck_upright()
                            and not self.puck_touched())  # fmt: skip
            return bool(self._slot_dist(p, value) <= rule[1] and p[2] <= 0.06)
        return bool(_test(v[fixture], rule))

    def symbolic(self) -> dict:
        """The symbolic state: one label per fixture (``ajar`` / ``none`` between labels)."""
        out = {}
        for f in FIXTURES:
            if f == "light":
                out[f] = "on" if self.data.userdata[U_LIGHT] > 0.5 else "off"
                continue
            hits = [val for val in LABELS[f] if self.check(f, val)]
            out[f] = hits[0] if hits else ("none" if f == "puck" else "ajar")
        return out

    # -- observations -----------------------------------------------------------------------

    def robot_state(self) -> np.ndarray:
        """q_t: hand position (3) and gripper opening (1, MetaWorld's finger distance / 0.1)."""
        d = self.data
        grip = np.clip(np.linalg.norm(d.body("rightclaw").xpos - d.body("leftclaw").xpos) / 0.1, 0.0, 1.0)
        return np.array([*d.body("hand").xpos, grip], dtype=np.float32)

    # -- privileged, never for a policy ----------------------------------------------------

    def privileged(self) -> dict:
        """Simulator truth for the expert and probes: NOT robot state. ``raw_obs``: the current
        subtask's 39-float MetaWorld observation (zeros before a subtask is set)."""
        raw = adapter_obs(self, self.subtask) if self.subtask else np.zeros(39)
        return {"raw_obs": raw, "symbolic": self.symbolic(), "values": self.values(), "tcp": self.tcp()}

    def tcp(self) -> np.ndarray:
        d = self.data
        return (d.site("rightEndEffector").xpos + d.site("leftEndEffector").xpos) / 2.0

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the current subtask (trivla_min.sim.chain_tasks)."""
        if self.subtask is None:
            raise RuntimeError("no subtask set: call set_instruction(text, subtask) first")
        return expert_for(self).act(self)

    # -- simulator state ------------------------------------------------------------------

    def set_sim_state(self, state: np.ndarray) -> None:
        """The shared state restore (it includes userdata: light and latch), then the lamp's colour."""
        super().set_sim_state(state)
        self._sync_lamp()

    def __repr__(self) -> str:
        return f"ChainEnv(image_size={self.config.image_size}, static={self.config.static_camera!r})"
