"""The chain task set: subtasks with preconditions and effects, their instructions, their experts,
and chains sampled as CALVIN samples them.

A subtask changes one fixture of :mod:`trivla_min.sim.chain_scene` from one symbolic value to another::

    subtask             fixture  precondition (label now)  effect (label after)
    open-drawer         drawer   closed                    open
    close-drawer        drawer   open                      closed
    open-window         window   closed                    open
    close-window        window   open                      closed
    turn-faucet-left    faucet   right or middle           left
    turn-faucet-right   faucet   left or middle            right
    turn-on-light       light    off                       on     (press the button)
    turn-off-light      light    on                        off    (press the button)
    move-puck-left      puck     right                     left   (pick and place)
    move-puck-right     puck     left                      right

Success of a subtask (:func:`judge`) is recomputed from the scene at every step: the effect holds
at its strict threshold (``ChainEnv.check(..., strict=True)``) and every other fixture keeps the
label it had when the subtask began; a changed label is a side effect, ends the subtask as a
failure and is reported by name.

Experts: MetaWorld's own scripted policies (``metaworld.policies``), each fed a 39-float observation
built for its subtask from the composed scene (:func:`adapter_obs`), with three fixes that the
composed scene needs (measured in tests/test_chains.py):
a lift with open fingers before travelling (no knocks on other fixtures), the pick-place grab
mapped to fully open while travelling, and the faucet policies run in a frame turned with the
handle, so their push is tangential from any angle.

Chains (:func:`sample_chains`): CALVIN's protocol: a seeded initial state, then a uniformly drawn
sequence of 5 subtasks each valid in the state the previous effects leave, with no two subtasks of
one category (here: one fixture). Evaluation chains and demonstration chains draw their scene
seeds from different namespaces, so no evaluation scene is ever demonstrated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from trivla_min.core.utils import derive_seed
from trivla_min.sim.chain_layout import FIXTURES, MOCAP_HIGH, sample_initial
from trivla_min.sim.variations import quiet_metaworld

if TYPE_CHECKING:
    from trivla_min.sim.chain_scene import ChainEnv

CHAIN_LENGTH = 5
TRAIN_PARAPHRASES = 2  # as trivla_min.sim.language: paraphrases[:2] may label demonstrations


@dataclass(frozen=True)
class Subtask:
    name: str
    fixture: str
    pre: tuple[str, ...]  # labels of the fixture in which the subtask may start
    effect: str  # the label it leaves
    canonical: str
    paraphrases: tuple[str, str, str, str]  # [:2] for training demos, [2:] held out


SUBTASKS: dict[str, Subtask] = {
    s.name: s
    for s in (
        Subtask("open-drawer", "drawer", ("closed",), "open", "open the drawer",
                ("pull the drawer out", "slide the drawer open by its handle",
                 "grab the drawer handle and pull it toward you", "pull out the drawer")),
        Subtask("close-drawer", "drawer", ("open",), "closed", "close the drawer",
                ("push the drawer shut", "slide the drawer back in",
                 "push the open drawer closed", "shut the drawer")),
        Subtask("open-window", "window", ("closed",), "open", "open the window",
                ("slide the window open", "push the window pane to the right",
                 "slide the sliding window open", "open the sliding window")),
        Subtask("close-window", "window", ("open",), "closed", "close the window",
                ("slide the window shut", "push the window pane to the left",
                 "slide the sliding window closed", "shut the window")),
        Subtask("turn-faucet-left", "faucet", ("right", "middle"), "left", "turn the faucet to the left",
                ("rotate the faucet handle left", "swing the tap handle to the left",
                 "turn the tap to the left side", "push the faucet handle over to the left")),
        Subtask("turn-faucet-right", "faucet", ("left", "middle"), "right", "turn the faucet to the right",
                ("rotate the faucet handle right", "swing the tap handle to the right",
                 "turn the tap to the right side", "push the faucet handle over to the right")),
        Subtask("turn-on-light", "light", ("off",), "on", "turn on the light",
                ("press the button to switch the lamp on", "switch the light on",
                 "push the button so the lamp lights up", "turn the lamp on")),
        Subtask("turn-off-light", "light", ("on",), "off", "turn off the light",
                ("press the button to switch the lamp off", "switch the light off",
                 "push the button so the lamp goes dark", "turn the lamp off")),
        Subtask("move-puck-left", "puck", ("right",), "left", "move the puck to the left slot",
                ("put the puck on the left spot", "pick up the puck and place it on the left",
                 "carry the puck over to the left marker", "place the puck in the left slot")),
        Subtask("move-puck-right", "puck", ("left",), "right", "move the puck to the right slot",
                ("put the puck on the right spot", "pick up the puck and place it on the right",
                 "carry the puck over to the right marker", "place the puck in the right slot")),
    )
}  # fmt: skip
SUBTASK_NAMES = tuple(SUBTASKS)


def canonical_instruction(subtask: str) -> str:
    return _get(subtask).canonical


def train_instructions(subtask: str) -> tuple[str, ...]:
    """The canonical wording and the first two paraphrases: the only ones on demonstrations."""
    s = _get(subtask)
    return (s.canonical, *s.paraphrases[:TRAIN_PARAPHRASES])


def heldout_instructions(subtask: str) -> tuple[str, ...]:
    """Paraphrases never put on a demonstration (for evaluation with new wordings)."""
    return _get(subtask).paraphrases[TRAIN_PARAPHRASES:]


def _get(subtask: str) -> Subtask:
    if subtask not in SUBTASKS:
        raise KeyError(f"unknown chain subtask {subtask!r}; subtasks: {', '.join(SUBTASK_NAMES)}")
    return SUBTASKS[subtask]


def _check_instructions() -> None:
    seen: dict[str, str] = {}
    for s in SUBTASKS.values():
        for text in (s.canonical, *s.paraphrases):
            assert text == text.strip().lower() and len(text.split()) <= 12, f"{s.name}: bad wording {text!r}"
            assert text not in seen, f"{s.name}: {text!r} already used by {seen[text]}"
            seen[text] = s.name


_check_instructions()

# ---------------------------------------------------------------------------------------------
# Symbolic planning and judging
# ---------------------------------------------------------------------------------------------


def valid(subtask: str, state: dict) -> bool:
    s = _get(subtask)
    return state[s.fixture] in s.pre


def apply(subtask: str, state: dict) -> dict:
    s = _get(subtask)
    return dict(state, **{s.fixture: s.effect})


def valid_subtasks(state: dict) -> list[str]:
    return [n for n in SUBTASK_NAMES if valid(n, state)]


def judge(env: ChainEnv, subtask: str, start: dict) -> tuple[bool, list[str]]:
    """(success, side effects) of ``subtask`` now, given the symbolic state at its start."""
    s = _get(subtask)
    sym = env.symbolic()
    side = [f for f in FIXTURES if f != s.fixture and sym[f] != start[f]]
    return bool((not side) and env.check(s.fixture, s.effect, strict=True)), side


def all_chains(state: dict, length: int = CHAIN_LENGTH) -> list[tuple[str, ...]]:
    """Every valid chain of ``length`` from ``state``: each step valid, one subtask per fixture."""
    out = []

    def grow(prefix: tuple[str, ...], st: dict, used: set):
        if len(prefix) == length:
            out.append(prefix)
            return
        for n in valid_subtasks(st):
            f = SUBTASKS[n].fixture
            if f not in used:
                grow(prefix + (n,), apply(n, st), used | {f})

    grow((), state, set())
    return out


def chain_from_seed(scene_seed: int, index: int = 0, split: str = "eval", length: int = CHAIN_LENGTH) -> dict:
    """The chain of one scene seed: its symbolic initial state (layout and hand start follow from
    the same seed in ``ChainEnv.reset``) and subtasks drawn uniformly among its valid chains."""
    initial = sample_initial(np.random.default_rng(scene_seed))
    options = all_chains(initial, length)
    pick = int(np.random.default_rng(derive_seed(scene_seed, "pick")).integers(len(options)))
    return {"index": index, "split": split, "scene_seed": int(scene_seed), "initial": initial,
            "subtasks": list(options[pick])}  # fmt: skip


def sample_chains(n: int, seed: int = 0, split: str = "eval", length: int = CHAIN_LENGTH) -> list[dict]:
    """``n`` chains, chain i from scene seed ``derive_seed(seed, "chains", split, i)``. The
    evaluation set is ``sample_chains(1000, 0, "eval")``; demonstrations use split ``train``
    (data_tools.make_chain_demos), another seed namespace, so no evaluation scene is demonstrated."""
    if split not in ("eval", "train"):
        raise ValueError(f"split must be 'eval' or 'train', got {split!r}")
    return [chain_from_seed(derive_seed(seed, "chains", split, i), i, split, length) for i in range(n)]


def subtask_starts(n: int, seed: int = 0) -> list[dict]:
    """One-subtask "chains" from random starts: for each subtask, ``n`` scenes whose initial
    state is sampled and then set to one of the subtask's preconditions (the expert statistic)."""
    out = []
    for name, s in SUBTASKS.items():
        for j in range(n):
            scene_seed = derive_seed(seed, "starts", name, j)
            initial = sample_initial(np.random.default_rng(scene_seed))
            initial[s.fixture] = s.pre[j % len(s.pre)]
            out.append({"index": len(out), "split": "starts", "scene_seed": scene_seed, "initial": initial,
                        "subtasks": [name]})  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------
# Experts: MetaWorld's policies through a per-subtask observation adapter
# ---------------------------------------------------------------------------------------------

POLICIES = {
    "open-drawer": "SawyerDrawerOpenV3Policy",
    "close-drawer": "SawyerDrawerCloseV3Policy",
    "open-window": "SawyerWindowOpenV3Policy",
    "close-window": "SawyerWindowCloseV3Policy",
    "turn-faucet-left": "SawyerFaucetCloseV3Policy",  # MetaWorld's faucet-close turns to -x
    "turn-faucet-right": "SawyerFaucetOpenV3Policy",
    "turn-on-light": "SawyerButtonPressTopdownV3Policy",
    "turn-off-light": "SawyerButtonPressTopdownV3Policy",
    "move-puck-left": "SawyerPickPlaceV3Policy",
    "move-puck-right": "SawyerPickPlaceV3Policy",
}
SAFE_Z = 0.32  # travel height: fingertips (~0.07 below the hand) clear the window handle at 0.2
LIFT_RADIUS = 0.03  # no lift and travel when the hand is already this close (xy) to its object
PUCK_GOAL_Z = 0.05  # hand height the pick-place expert carries the puck at (puck centre ~0.02)


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _faucet_frame(env: ChainEnv) -> tuple[np.ndarray, np.ndarray]:
    """(hinge centre, rotation world<-handle frame): in the handle frame the handle points at the
    robot, as MetaWorld's faucet policies assume."""
    return env.data.body("faucet/faucet_link2").xpos.copy(), _rot(env.values()["faucet"])


def object_pos(env: ChainEnv, subtask: str) -> np.ndarray:
    """The point MetaWorld's env of this subtask reports as obs[4:7], in world coordinates."""
    d = env.data
    f = SUBTASKS[subtask].fixture
    if f == "drawer":
        dz = 0.0 if subtask == "open-drawer" else 0.05
        return d.body("drawer/drawer_link").xpos + np.array([0.0, -0.16, dz])
    if f == "window":
        return d.site("window/handleOpenStart" if subtask == "open-window" else "window/handleCloseStart").xpos.copy()
    if f == "faucet":
        site = "faucet/handleStartClose" if subtask == "turn-faucet-left" else "faucet/handleStartOpen"
        return d.site(site).xpos + np.array([0.0, 0.0, -0.01])
    if f == "light":
        return d.body("button/button").xpos + np.array([0.0, 0.0, 0.193])
    return env.values()["puck"]


def adapter_obs(env: ChainEnv, subtask: str) -> np.ndarray:
    """MetaWorld's 39 floats for ``subtask``'s expert: hand, gripper, its object's position and
    quaternion, the same 18 again as the previous frame, and the goal (pick-place only).
    Faucet subtasks: positions in the handle frame (see :func:`_faucet_frame`)."""
    st = env.robot_state().astype(np.float64)
    hand, obj = st[:3].copy(), object_pos(env, subtask)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    goal = np.zeros(3)
    f = SUBTASKS[subtask].fixture
    if f == "faucet":
        c, rot = _faucet_frame(env)
        hand, obj = c + rot.T @ (hand - c), c + rot.T @ (obj - c)
    elif f == "puck":
        a = env._qadr["puck"]
        quat = env.data.qpos[a + 3 : a + 7].copy()
        goal = np.array([*env.layout[f"slot_{SUBTASKS[subtask].effect}"], PUCK_GOAL_Z])
    cur = np.zeros(18)
    cur[:3], cur[3], cur[4:7], cur[7:11] = hand, st[3], obj, quat
    return np.concatenate([cur, cur, goal])


class Expert:
    """One subtask's scripted expert: MetaWorld's policy with the fixes of the module docstring.

    Phases: ``lift`` (fingers open, straight up to the travel height) and ``travel`` (level, to
    above the object) when it starts farther than LIFT_RADIUS from its object, so that a start
    next to another fixture knocks nothing; then ``policy``: MetaWorld's policy on
    :func:`adapter_obs`. Pick-place also releases the puck over its slot (MetaWorld's policy
    never lets go) and keeps the fingers open while travelling."""

    def __init__(self, subtask: str):
        import metaworld.policies as mp

        quiet_metaworld()  # "Constant(s) may be too high" on most steps
        self.subtask = subtask
        self.fixture = SUBTASKS[subtask].fixture
        self.policy = getattr(mp, POLICIES[subtask])()
        self.phase: str | None = None  # decided on the first call
        self.travel_z = SAFE_Z

    def act(self, env: ChainEnv) -> np.ndarray:
        hand = env.robot_state()[:3].astype(np.float64)
        obj = object_pos(env, self.subtask)
        if self.phase is None:
            far = np.linalg.norm(hand[:2] - obj[:2]) > LIFT_RADIUS
            self.phase = "lift" if far else "policy"
            self.travel_z = min(MOCAP_HIGH[2] - 0.01, max(SAFE_Z, hand[2], obj[2] + 0.1))
        if self.phase == "lift":
            if hand[2] < self.travel_z - 0.01:
                return np.array([0.0, 0.0, 1.0, -1.0], dtype=np.float32)
            self.phase = "travel"
        if self.phase == "travel":
            d = np.array([obj[0] - hand[0], obj[1] - hand[1], self.travel_z - hand[2]])
            if np.linalg.norm(d[:2]) > LIFT_RADIUS:  # a straight line (per-axis clipping would bend it)
                v = 10.0 * d
                return np.array([*(v / max(1.0, np.abs(v).max())), -1.0], dtype=np.float32)
            self.phase = "policy"
        obs = adapter_obs(env, self.subtask)
        if self.fixture == "puck" and np.linalg.norm(obs[4:6] - obs[36:38]) <= 0.015 and obs[6] < 0.05:
            if obs[3] < 0.9:  # over the slot: open the fingers, then rise
                return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
            return np.array([0.0, 0.0, 0.5, -1.0], dtype=np.float32)
        a = np.asarray(self.policy.get_action(obs), dtype=np.float64).copy()
        if self.fixture == "faucet":
            a[:3] = _faucet_frame(env)[1] @ a[:3]  # handle frame -> world
        elif self.fixture == "puck" and a[3] <= 0.0:
            a[3] = -1.0  # MetaWorld sends 0 while travelling: fingers would drift half closed
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def expert_for(env: ChainEnv) -> Expert:
    """The env's expert for its current subtask (a new one whenever the subtask changes)."""
    cur = getattr(env, "_chain_expert", None)
    if cur is None or cur[0] is not env._subtask_token:
        cur = (env._subtask_token, Expert(env.subtask))
        env._chain_expert = cur
    return cur[1]
