"""Hand-written language instructions for the 50 MetaWorld v3 tasks.

Each task has one ``canonical`` instruction (a short imperative sentence) and exactly four hand-written
``paraphrases`` that vary verbs, word order and detail while still naming the task unambiguously, so that
near-identical tasks (``button-press`` / ``button-press-topdown`` / ``button-press-wall``, the ``-side`` and
``-back`` plate and handle variants, ...) stay distinguishable from the text alone.

Train / held-out split
----------------------
Only the canonical instruction and the first ``TRAIN_PARAPHRASES`` paraphrases may be attached to training
demonstrations (:func:`train_instructions`). The remaining paraphrases (:func:`heldout_instructions`) are
never seen during training and are reserved for evaluating whether the policy generalises to new wordings of
a known task, rather than memorising the exact strings it was trained on. Keeping the split as a fixed
prefix of a hand-written tuple makes it deterministic and reproducible without any seeding.

Conventions: every string is lower case ASCII, has no trailing period, is at most 12 words long, and no
string appears twice anywhere in the table. :func:`_check_table` enforces this at import time so that a bad
edit fails loudly. Task names are given without the ``-v3`` suffix; the lookup functions accept either form.

Geometry notes (the robot base is at the near edge of the table): the ``-back`` plate tasks start with the
plate inside the goal cabinet and slide it back out toward the robot; ``push-back`` moves the puck back
toward the robot; ``coffee-pull`` pulls the mug out from under the machine and ``coffee-push`` pushes it under.
"""

from __future__ import annotations

import difflib

from trivla_min.sim.tasks import normalize_task_name

TRAIN_PARAPHRASES = 2  # paraphrases[:2] may be used for training demos; paraphrases[2:] are held out

_SUFFIX = "-v3"
_NUM_TASKS = 50
_NUM_PARAPHRASES = 4
_MAX_WORDS = 12

INSTRUCTIONS: dict[str, dict[str, object]] = {
    "assembly": {
        "canonical": "put the ring onto the peg",
        "paraphrases": (
            "grab the ring by its handle and place it over the peg",
            "slide the round nut down onto the peg",
            "grab the ring and drop it onto the upright peg",
            "assemble the ring onto the peg on the table",
        ),
    },
    "basketball": {
        "canonical": "put the ball in the hoop",
        "paraphrases": (
            "pick up the basketball and dunk it through the hoop",
            "grab the ball and drop it into the basket",
            "lift the ball with the gripper and place it in the hoop",
            "score a basket by putting the ball through the hoop",
        ),
    },
    "bin-picking": {
        "canonical": "move the cube from one bin to the other",
        "paraphrases": (
            "pick the cube out of one bin and drop it into another",
            "transfer the block from its bin into the other bin",
            "grab the cube and place it in the target bin",
            "lift the small block out of one bin and into the other",
        ),
    },
    "box-close": {
        "canonical": "put the lid on the box",
        "paraphrases": (
            "pick up the lid and place it on top of the box",
            "close the box by setting its lid on it",
            "grab the box lid and cover the box with it",
            "lift the lid with the gripper and close the box",
        ),
    },
    "button-press-topdown": {
        "canonical": "press the button from above",
        "paraphrases": (
            "push the button straight down from the top",
            "press down on the button with the gripper from above",
            "lower the gripper onto the button and press it downward",
            "push the upward facing button down from the top",
        ),
    },
    "button-press-topdown-wall": {
        "canonical": "press the button from above past the wall",
        "paraphrases": (
            "reach over the wall and push the button straight down",
            "press the button down from the top with a wall in front",
            "get around the wall and press the button downward from above",
            "push the upward facing button down despite the wall beside it",
        ),
    },
    "button-press": {
        "canonical": "press the button from the front",
        "paraphrases": (
            "push the button horizontally with the gripper",
            "push forward on the front facing button",
            "move the gripper forward to press the button in",
            "poke the button in by pushing it horizontally forward",
        ),
    },
    "button-press-wall": {
        "canonical": "press the button behind the wall",
        "paraphrases": (
            "get around the wall and push the button forward",
            "press the button from the front with a wall in the way",
            "reach past the wall in front of the button and press it",
            "avoid the wall blocking the button and push the button in",
        ),
    },
    "coffee-button": {
        "canonical": "press the button on the coffee machine",
        "paraphrases": (
            "push the coffee machine button with the gripper",
            "start the coffee machine by pressing its button",
            "push in the button on the front of the coffee machine",
            "hit the button on the coffee maker",
        ),
    },
    "coffee-pull": {
        "canonical": "pull the mug away from the coffee machine",
        "paraphrases": (
            "grab the coffee mug and pull it out from the machine",
            "drag the cup back from under the coffee maker",
            "pull the coffee cup out of the coffee machine to the goal",
            "slide the mug away from the coffee machine toward the target",
        ),
    },
    "coffee-push": {
        "canonical": "push the mug under the coffee machine",
        "paraphrases": (
            "slide the coffee cup into place beneath the coffee maker",
            "push the cup forward until it sits under the coffee machine",
            "move the mug under the spout of the coffee machine",
            "grab the mug and push it beneath the coffee machine",
        ),
    },
    "dial-turn": {
        "canonical": "turn the dial",
        "paraphrases": (
            "rotate the dial on the table with the gripper",
            "spin the knob of the dial to the goal",
            "twist the dial around half a turn",
            "turn the round dial to the target position",
        ),
    },
    "disassemble": {
        "canonical": "take the ring off the peg",
        "paraphrases": (
            "lift the ring up and off the peg",
            "grab the ring by its handle and pull it off the peg",
            "remove the round nut from the peg",
            "disassemble the ring from the peg by lifting it away",
        ),
    },
    "door-close": {
        "canonical": "close the door",
        "paraphrases": (
            "push the door shut",
            "swing the open door closed with the gripper",
            "shut the open door of the cabinet",
            "push on the door until it closes",
        ),
    },
    "door-lock": {
        "canonical": "turn the lock on the door",
        "paraphrases": (
            "lock the door by turning its lock",
            "rotate the lock on the door into the locked position",
            "twist the door lock clockwise to lock it",
            "engage the lock on the door by turning it",
        ),
    },
    "door-open": {
        "canonical": "open the door",
        "paraphrases": (
            "pull the door open",
            "swing the door open with the gripper by its handle",
            "grab the door handle and pull the door open",
            "open the cabinet door all the way",
        ),
    },
    "door-unlock": {
        "canonical": "unlock the door",
        "paraphrases": (
            "turn the lock on the door to unlock it",
            "rotate the door lock counterclockwise to unlock it",
            "twist the lock on the door into the unlocked position",
            "release the door lock by turning it back",
        ),
    },
    "hand-insert": {
        "canonical": "insert the hand into the hole",
        "paraphrases": (
            "put the gripper down into the hole in the table",
            "grab the puck and push it down into the hole by hand",
            "lower the hand holding the puck into the hole",
            "insert the gripper and the puck into the hole in the table",
        ),
    },
    "drawer-close": {
        "canonical": "close the drawer",
        "paraphrases": (
            "push the drawer shut",
            "slide the open drawer closed with the gripper",
            "push the drawer back into the cabinet",
            "shut the drawer by pushing it in",
        ),
    },
    "drawer-open": {
        "canonical": "open the drawer",
        "paraphrases": (
            "pull the drawer open",
            "grab the drawer handle and pull it out",
            "slide the drawer out of the cabinet",
            "open the drawer by sliding it toward the robot",
        ),
    },
    "faucet-open": {
        "canonical": "open the faucet",
        "paraphrases": (
            "turn the faucet handle to open it",
            "rotate the tap handle to turn the water on",
            "twist the faucet handle counterclockwise to open it",
            "turn on the faucet by rotating its handle",
        ),
    },
    "faucet-close": {
        "canonical": "close the faucet",
        "paraphrases": (
            "turn the faucet handle to close it",
            "rotate the tap handle to turn the water off",
            "twist the faucet handle clockwise to close it",
            "turn off the faucet by rotating its handle",
        ),
    },
    "hammer": {
        "canonical": "hammer the nail in",
        "paraphrases": (
            "pick up the hammer and drive the nail into the wall",
            "grab the hammer and hit the nail with it",
            "use the hammer to pound the nail in",
            "strike the nail with the hammer until it goes in",
        ),
    },
    "handle-press-side": {
        "canonical": "press the handle down from the side",
        "paraphrases": (
            "push the side facing handle downward",
            "press down on the handle from the side with the gripper",
            "approach the handle sideways and push it down",
            "push the handle down, reaching it from the side",
        ),
    },
    "handle-press": {
        "canonical": "press the handle down",
        "paraphrases": (
            "push the handle downward from the front",
            "press down on the front facing handle with the gripper",
            "push the handle in front of the robot all the way down",
            "lower the handle by pressing on it from the front",
        ),
    },
    "handle-pull-side": {
        "canonical": "pull the handle up from the side",
        "paraphrases": (
            "lift the side facing handle upward",
            "pull up on the handle from the side with the gripper",
            "approach the handle sideways and pull it up",
            "raise the handle, reaching it from the side",
        ),
    },
    "handle-pull": {
        "canonical": "pull the handle up",
        "paraphrases": (
            "lift the handle upward from the front",
            "pull up on the front facing handle with the gripper",
            "raise the handle in front of the robot all the way up",
            "pull the handle upward from the front until it stops",
        ),
    },
    "lever-pull": {
        "canonical": "pull the lever up",
        "paraphrases": (
            "lift the lever upward with the gripper",
            "raise the lever arm",
            "rotate the lever up by pulling on it",
            "flip the lever upward until it points to the top",
        ),
    },
    "pick-place-wall": {
        "canonical": "pick and place the puck over the wall",
        "paraphrases": (
            "lift the puck over the wall and put it on the goal",
            "carry the puck over the wall to the target",
            "pick up the puck and set it down beyond the wall",
            "move the puck to the goal by lifting it over the wall",
        ),
    },
    "pick-out-of-hole": {
        "canonical": "lift the peg out of the hole",
        "paraphrases": (
            "pull the peg up and out of the hole",
            "grab the peg in the hole and lift it out",
            "pick the peg out of the hole in the table",
            "remove the peg from the hole by pulling it upward",
        ),
    },
    "pick-place": {
        "canonical": "pick up the puck and place it at the goal",
        "paraphrases": (
            "grab the puck and put it on the target",
            "lift the puck and set it down at the goal position",
            "move the puck to the goal by picking it up",
            "pick the puck off the table and place it at the target",
        ),
    },
    "plate-slide": {
        "canonical": "slide the plate into the goal",
        "paraphrases": (
            "push the plate forward into the goal",
            "slide the plate across the table into the cabinet",
            "push the plate away from the robot into the goal",
            "move the plate straight ahead into the goal cabinet",
        ),
    },
    "plate-slide-side": {
        "canonical": "slide the plate sideways into the goal",
        "paraphrases": (
            "push the plate to the side into the goal",
            "slide the plate across the table sideways into the cabinet",
            "push the plate laterally into the goal from the side",
            "move the plate sideways into the goal cabinet",
        ),
    },
    "plate-slide-back": {
        "canonical": "slide the plate back out of the goal",
        "paraphrases": (
            "pull the plate back toward the robot out of the goal",
            "slide the plate backward from the cabinet to the target",
            "drag the plate back out of the goal cabinet",
            "bring the plate back across the table out of the cabinet",
        ),
    },
    "plate-slide-back-side": {
        "canonical": "slide the plate back out of the goal sideways",
        "paraphrases": (
            "pull the plate sideways back out of the goal",
            "slide the plate back out of the cabinet to the side",
            "drag the plate laterally back out of the goal cabinet",
            "bring the plate back out of the goal from the side",
        ),
    },
    "peg-insert-side": {
        "canonical": "insert the peg into the hole from the side",
        "paraphrases": (
            "push the peg sideways into the hole",
            "grab the peg and slide it into the side hole",
            "pick up the peg and insert it horizontally into the hole",
            "put the peg into the hole on the side of the box",
        ),
    },
    "peg-unplug-side": {
        "canonical": "pull the peg out sideways",
        "paraphrases": (
            "unplug the peg from the side hole",
            "grab the peg and slide it out of the hole horizontally",
            "remove the peg from the hole by pulling it sideways",
            "unplug the peg by pulling it out to the side",
        ),
    },
    "soccer": {
        "canonical": "kick the ball into the goal",
        "paraphrases": (
            "push the soccer ball into the net",
            "shoot the ball into the goal with the gripper",
            "roll the soccer ball across the table into the goal",
            "score a goal by pushing the ball into the net",
        ),
    },
    "stick-push": {
        "canonical": "use the stick to push the thermos",
        "paraphrases": (
            "grab the stick and push the thermos with it",
            "pick up the stick and shove the thermos to the goal",
            "push the thermos forward using the stick as a tool",
            "push the thermos away with the stick in the gripper",
        ),
    },
    "stick-pull": {
        "canonical": "use the stick to pull the thermos",
        "paraphrases": (
            "grab the stick and pull the thermos with it",
            "pick up the stick and drag the thermos to the goal",
            "pull the thermos back using the stick as a hook",
            "hook the thermos handle with the stick and pull it",
        ),
    },
    "push": {
        "canonical": "push the puck to the goal",
        "paraphrases": (
            "slide the puck across the table to the target",
            "push the puck along the table to the goal position",
            "move the puck to the goal by pushing it",
            "shove the puck over to the target with the gripper",
        ),
    },
    "push-wall": {
        "canonical": "push the puck around the wall to the goal",
        "paraphrases": (
            "slide the puck past the wall to the target",
            "push the puck to the goal, going around the wall",
            "move the puck around the wall by pushing it to the goal",
            "push the puck around the obstacle wall onto the target",
        ),
    },
    "push-back": {
        "canonical": "push the puck back to the goal",
        "paraphrases": (
            "slide the puck back toward the robot to the target",
            "pull the puck back to the goal position",
            "move the puck backward across the table to the goal",
            "bring the puck back toward the arm onto the target",
        ),
    },
    "reach": {
        "canonical": "move the gripper to the goal",
        "paraphrases": (
            "reach the target point with the gripper",
            "move the hand to the goal position",
            "extend the arm so the gripper touches the target",
            "position the end effector at the goal point",
        ),
    },
    "reach-wall": {
        "canonical": "reach the goal behind the wall",
        "paraphrases": (
            "move the gripper over the wall to the target",
            "reach past the wall to the goal position",
            "bring the gripper to the goal beyond the wall",
            "reach over the wall and touch the target point",
        ),
    },
    "shelf-place": {
        "canonical": "put the block on the shelf",
        "paraphrases": (
            "pick up the block and place it on the shelf",
            "lift the cube onto the shelf",
            "grab the block and set it on the shelf at the goal",
            "place the block onto the shelf with the gripper",
        ),
    },
    "sweep-into": {
        "canonical": "sweep the puck into the hole",
        "paraphrases": (
            "push the puck across the table into the hole",
            "slide the puck into the hole in the table",
            "sweep the puck sideways until it drops into the hole",
            "brush the puck along the table into the hole with the gripper",
        ),
    },
    "sweep": {
        "canonical": "sweep the puck off the table",
        "paraphrases": (
            "push the puck off the edge of the table",
            "slide the puck over the table edge",
            "sweep the puck sideways until it falls off the table",
            "brush the puck off the table with the gripper",
        ),
    },
    "window-open": {
        "canonical": "slide the window open",
        "paraphrases": (
            "open the window by sliding it sideways",
            "push the window open with the gripper",
            "grab the window handle and slide it open",
            "open the sliding window",
        ),
    },
    "window-close": {
        "canonical": "slide the window closed",
        "paraphrases": (
            "close the window by sliding it sideways",
            "push the window shut with the gripper",
            "grab the window handle and slide it closed",
            "close the sliding window",
        ),
    },
}


def _normalize(task: str) -> str:
    """Map ``"drawer-open-v3"`` or ``"drawer-open"`` to the table key, raising ``KeyError`` if unknown."""
    name = normalize_task_name(task)
    if name not in INSTRUCTIONS:
        matches = difflib.get_close_matches(name, list(INSTRUCTIONS), n=3)
        hint = f"; did you mean {', '.join(repr(m) for m in matches)}?" if matches else ""
        raise KeyError(f"unknown MetaWorld task {task!r}{hint}")
    return name


def _paraphrases(task: str) -> tuple[str, ...]:
    paraphrases = INSTRUCTIONS[_normalize(task)]["paraphrases"]
    assert isinstance(paraphrases, tuple)
    return paraphrases


def canonical_instruction(task: str) -> str:
    """The canonical instruction for ``task`` (with or without the ``-v3`` suffix)."""
    canonical = INSTRUCTIONS[_normalize(task)]["canonical"]
    assert isinstance(canonical, str)
    return canonical


def train_instructions(task: str) -> tuple[str, ...]:
    """Instructions allowed on training demos: the canonical one plus the first ``TRAIN_PARAPHRASES``."""
    return (canonical_instruction(task), *_paraphrases(task)[:TRAIN_PARAPHRASES])


def heldout_instructions(task: str) -> tuple[str, ...]:
    """Paraphrases never used for training, reserved for evaluating generalisation to new wordings."""
    return _paraphrases(task)[TRAIN_PARAPHRASES:]


def all_instructions(task: str) -> tuple[str, ...]:
    """The canonical instruction followed by all paraphrases."""
    return (canonical_instruction(task), *_paraphrases(task))


def _check_table() -> None:
    """Assert the table is well formed; runs at import time so a bad edit fails loudly."""
    assert len(INSTRUCTIONS) == _NUM_TASKS, f"expected {_NUM_TASKS} tasks, got {len(INSTRUCTIONS)}"
    assert 0 < TRAIN_PARAPHRASES < _NUM_PARAPHRASES
    seen: dict[str, str] = {}
    for task, entry in INSTRUCTIONS.items():
        assert not task.endswith(_SUFFIX), f"task key {task!r} must not carry the {_SUFFIX!r} suffix"
        assert set(entry) == {"canonical", "paraphrases"}, f"{task}: unexpected fields {sorted(entry)}"
        canonical, paraphrases = entry["canonical"], entry["paraphrases"]
        assert isinstance(canonical, str), f"{task}: canonical must be a str"
        assert isinstance(paraphrases, tuple), f"{task}: paraphrases must be a tuple"
        assert len(paraphrases) == _NUM_PARAPHRASES, f"{task}: expected {_NUM_PARAPHRASES} paraphrases"
        for text in (canonical, *paraphrases):
            assert isinstance(text, str), f"{task}: {text!r} is not a str"
            assert text and text == text.strip(), f"{task}: {text!r} is empty or has outer whitespace"
            assert text == text.lower(), f"{task}: {text!r} is not lower case"
            assert text.isascii(), f"{task}: {text!r} is not ASCII"
            assert not text.endswith("."), f"{task}: {text!r} ends with a period"
            assert len(text.split()) <= _MAX_WORDS, f"{task}: {text!r} has more than {_MAX_WORDS} words"
            assert text not in seen, f"{task}: {text!r} already used by {seen.get(text)!r}"
            seen[text] = task


_check_table()
