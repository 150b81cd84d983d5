"""The robot as a policy sees it, and the cameras: names and sizes only (no simulator import), so
model code (System 1's state encoder) and data code can read them without loading MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass

SUPPORTED_IMAGE_SIZES = (64, 96, 128, 224)

# MetaWorld's corner cameras are defined upside down: their images need a 180-degree turn.
ROTATED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")


def check_views(image_size: int, *cameras: str) -> None:
    """Raise ValueError if ``image_size`` or one of ``cameras`` is not one the renderer supports."""
    if image_size not in SUPPORTED_IMAGE_SIZES:
        raise ValueError(f"unsupported image size {image_size}; supported: {SUPPORTED_IMAGE_SIZES}")
    for cam in cameras:
        if cam not in CAMERAS:
            raise ValueError(f"unknown camera {cam!r}; MetaWorld cameras: {CAMERAS}")


STATE_NAMES = ("hand_x", "hand_y", "hand_z", "gripper_open")
ACTION_NAMES = ("dx", "dy", "dz", "grip")


@dataclass(frozen=True)
class Embodiment:
    """What a policy needs to know of a robot: its name and the sizes of state and action."""

    name: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: float = -1.0
    action_high: float = 1.0

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)


SAWYER = Embodiment("sawyer", STATE_NAMES, ACTION_NAMES)
EMBODIMENTS = {"sawyer": SAWYER}
