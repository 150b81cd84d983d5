"""The chain scene's layout as data: fixtures, their MetaWorld parts and nominal positions, slots,
symbolic labels and success thresholds, and the seeded sampling of a scene's layout and initial
state. Used by the scene (trivla_min.sim.chain_scene) and the task set (trivla_min.sim.chain_tasks),
so that neither imports the other's internals; the table of positions is in chain_scene's docstring.
"""

from __future__ import annotations

import numpy as np

FIXTURES = ("drawer", "window", "faucet", "light", "puck")
# prefix -> (MetaWorld task file, wrapper body, nominal position)
PARTS = {
    "drawer": ("sawyer_xyz/sawyer_drawer.xml", "drawer", (0.17, 0.87, 0.0)),  # y <= 0.89: the back wall
    "window": ("sawyer_xyz/sawyer_window_horizontal.xml", "window", (-0.22, 0.86, 0.202)),
    "button": ("sawyer_xyz/sawyer_button_press_topdown.xml", "box", (0.47, 0.72, 0.115)),
    "faucet": ("sawyer_xyz/sawyer_faucet.xml", "faucetBase", (-0.32, 0.58, 0.0)),
}
SLOTS = {"left": (-0.10, 0.45), "right": (0.05, 0.45)}
LAMP_OFFSET = (0.0, 0.17, -0.06)  # from the button box body: behind it, on a post
JITTER = 0.02  # fixtures move uniformly in [-JITTER, JITTER] along x and y at each reset
SLOT_JITTER = 0.01
PUCK_Z = 0.02  # the puck's centre when it rests on the table
HAND_START_LOW = np.array([-0.15, 0.40, 0.15])
HAND_START_HIGH = np.array([0.15, 0.48, 0.30])  # y <= 0.48: clear of the open drawer front
MOCAP_LOW = np.array([-0.5, 0.35, 0.04])
MOCAP_HIGH = np.array([0.5, 0.95, 0.45])
ACTION_SCALE = 0.01  # m per step at full action, as MetaWorld
FRAME_SKIP = 5
FAUCET_RADIUS = 0.175  # hinge axis to the handle's end sites
LAMP_ON = (1.0, 0.85, 0.1, 1.0)
LAMP_OFF = (0.25, 0.25, 0.25, 1.0)

# Symbolic labels (with margins) and the stricter success thresholds of each effect.
# drawer joint q in [-0.16, 0] (0 closed), window slide in [0, 0.2] (0.2 open), faucet angle in
# [-pi/2, pi/2] (+pi/2: handle to the right, MetaWorld's "open"), button depression in m.
LABELS = {
    "drawer": {"closed": ("ge", -0.03), "open": ("le", -0.10)},
    "window": {"closed": ("le", 0.05), "open": ("ge", 0.14)},
    "faucet": {"left": ("le", -1.0), "right": ("ge", 1.0), "middle": ("in", (-0.35, 0.35))},
    "puck": {"left": ("near", 0.05), "right": ("near", 0.05)},
}
SUCCESS = {
    # MetaWorld's drawer-close check (handle within 0.055): q >= -0.013; its drawer-open check
    # (0.03 of the full 0.2 pull) is only met by pushing into the joint limit, so 0.13 of 0.16.
    "drawer": {"closed": ("ge", -0.013), "open": ("le", -0.13)},
    # MetaWorld: |dx| <= 0.05 of the handle's goal, i.e. q <= 0.04 closed, q >= 0.19 open.
    "window": {"closed": ("le", 0.04), "open": ("ge", 0.17)},
    # MetaWorld: handle end within 0.07 of its goal, i.e. within 0.4 rad of +-pi/2.
    "faucet": {"left": ("le", -1.17), "right": ("ge", 1.17)},
    "puck": {"left": ("near", 0.03), "right": ("near", 0.03)},
}
BUTTON_PRESSED = 0.024  # MetaWorld's button-press-topdown check: |z - hole z| <= 0.024
BUTTON_RELEASED = 0.05  # the latch opens again once the button has risen this far
# Initial values a chain can start from, sampled uniformly within each range.
INITIAL = {
    "drawer": {"closed": (-0.004, 0.0), "open": (-0.16, -0.145)},
    "window": {"closed": (0.0, 0.02), "open": (0.18, 0.2)},
    "faucet": {"left": (-1.57, -1.35), "right": (1.35, 1.57), "middle": (-0.2, 0.2)},
    "light": {"off": (0, 0), "on": (1, 1)},
    "puck": {"left": (0, 0), "right": (0, 0)},
}
JOINTS = {"drawer": "drawer/goal_slidey", "window": "window/window_slide", "faucet": "faucet/knob_Joint_1"}


def sample_layout(rng: np.random.Generator) -> dict:
    """Fixture positions and slot centres for one scene: nominal + uniform jitter in x, y."""
    layout = {}
    for prefix, (_, _, pos) in PARTS.items():
        layout[prefix] = [float(pos[0] + rng.uniform(-JITTER, JITTER)), float(pos[1] + rng.uniform(-JITTER, JITTER)),
                          float(pos[2])]  # fmt: skip
    for name, (x, y) in SLOTS.items():
        layout[f"slot_{name}"] = [float(x + rng.uniform(-SLOT_JITTER, SLOT_JITTER)),
                                  float(y + rng.uniform(-SLOT_JITTER, SLOT_JITTER))]  # fmt: skip
    return layout


def sample_initial(rng: np.random.Generator) -> dict:
    """A symbolic initial state: one value per fixture, uniformly."""
    return {f: str(rng.choice(sorted(INITIAL[f]))) for f in FIXTURES}
