"""The ``trivla-min`` command: one light CLI over the functions the chapters call.

Each subcommand lives in the module that implements it, as a ``main(argv) -> int`` function; this
file only maps names to modules, so ``trivla-min --help`` stays fast (nothing heavy is imported).
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module, one-line help). A module is imported only when its command runs.
COMMANDS: dict[str, tuple[str, str]] = {
    "make-demos": ("data_tools.make_demos", "generate scripted-expert demonstrations"),
    "inspect": ("data_tools.inspect", "print and verify a demonstration dataset"),
    "contact-sheet": ("data_tools.contact_sheet", "draw both views across tasks and time"),
    "train-video": ("trivla_min.video_train", "train System 3, the video diffusion model"),
    "train-vlm": ("trivla_min.vlm_train", "pretrain System 2's vision tower on simulator captions"),
    "train-policy": ("trivla_min.policy_train", "train System 1 on frozen System 2 + 3 features"),
    "eval": ("trivla_min.evaluate", "closed-loop MetaWorld evaluation of a trained policy"),
    "ablation": ("trivla_min.ablation", "the paper's Table 4: train, evaluate and time the three variants"),
    "reproduce": ("trivla_min.reproduce", "the end-to-end mini reproduction (README's main job)"),
    "bench": ("trivla_min.bench", "benchmarks: render, system2, system3, policy"),
}


def _usage() -> str:
    lines = ["usage: trivla-min COMMAND [ARGS]", "", "commands:"]
    for name, (_, doc) in COMMANDS.items():
        lines.append(f"  {name:<14} {doc}")
    lines.append("\nrun 'trivla-min COMMAND --help' for a command's options")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name == module_name:
            print(f"error: command {name!r} is not available in this version ({module_name} is missing)",
                  file=sys.stderr)  # fmt: skip
            return 2
        raise
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
