"""The ``trivla-min`` command: one light CLI over the functions the chapters call.

Each subcommand lives in the module that implements it, as a ``main(argv) -> int`` function; this
file only maps names to modules, so ``trivla-min --help`` stays fast (nothing heavy is imported).
"""

from __future__ import annotations

import importlib
import os
import sys

# subcommand -> (module, one-line help). A module is imported only when its command runs.
COMMANDS: dict[str, tuple[str, str]] = {
    "make-demos": ("data_tools.make_demos", "generate scripted-expert demonstrations"),
    "make-corpus": ("data_tools.make_corpus", "generate the 47-task pretraining corpus for System 2 and 3"),
    "inspect": ("data_tools.inspect", "print and verify a demonstration dataset"),
    "contact-sheet": ("data_tools.contact_sheet", "draw both views across tasks and time"),
    "train-video": ("trivla_min.system3.train", "train System 3, the video diffusion model"),
    "train-vlm": ("trivla_min.system2.train", "pretrain System 2's vision tower on simulator captions"),
    "pretrain": ("trivla_min.experiments.pretrain", "pretrain System 2 and 3 on the 47-task corpus; ship checkpoints"),
    "checkpoints": ("trivla_min.core.checkpoints", "verify the shipped checkpoints, or ship a trained policy"),
    "train-policy": ("trivla_min.system1.train", "train System 1 on frozen System 2 + 3 features"),
    "eval": ("trivla_min.experiments.evaluate", "closed-loop MetaWorld evaluation of a trained policy"),
    "scenes": (
        "trivla_min.sim.scene_check",
        "the held-out evaluation scenes: list them, check them disjoint from training",
    ),
    "probes": ("trivla_min.experiments.probes_prior", "probe System 2/3's priors on held-out episodes"),
    "compare": ("trivla_min.experiments.stats", "success with bootstrap intervals over scenes and seeds; paired A - B"),
    "eval-chains": ("trivla_min.experiments.chain_eval", "5-subtask chains in one scene: CALVIN's average length"),
    "ablation": ("trivla_min.experiments.ablation", "the paper's Table 4: train, evaluate and time the three variants"),
    "sweep": ("trivla_min.experiments.sweep", "Table 4's second budget per row, chosen on validation scenes"),
    "oracle": ("trivla_min.experiments.oracle", "bounds: System 1 on features of the TRUE future (privileged)"),
    "reproduce": ("trivla_min.experiments.reproduce", "the end-to-end mini reproduction (README's main job)"),
    "bench": ("trivla_min.bench", "benchmarks: render, system2, system3, policy"),
}


def _usage() -> str:
    lines = ["usage: trivla-min COMMAND [ARGS]", "", "commands:"]
    for name, (_, doc) in COMMANDS.items():
        lines.append(f"  {name:<14} {doc}")
    lines.append("\nrun 'trivla-min COMMAND --help' for a command's options")
    return "\n".join(lines)


def _one_line(e: BaseException) -> str:
    if isinstance(e, KeyError) and e.args:
        msg = str(e.args[0])
    elif isinstance(e, OSError) and e.strerror and e.filename:
        msg = f"{e.filename}: {e.strerror}"
    else:
        msg = str(e) or type(e).__name__
    return " ".join(msg.split())


def run_command(main, argv: list[str] | None = None) -> int:
    """Run a command's ``main(argv)`` as a process does: bad input reported by the code below it
    (a ValueError, KeyError or OSError, or a ``SystemExit("error: ...")``) becomes one line on
    stderr and exit code 2, never a traceback (set TRIVLA_TRACEBACK=1 to see one); a closed
    output pipe (``... | head``) ends the command quietly with 141, the shell's code for SIGPIPE."""
    try:
        rc = int(main(argv) or 0)
        sys.stdout.flush()  # a pipe closed early fails here, inside the handler, not at exit
        return rc
    except BrokenPipeError:
        # stdout is gone: point it at /dev/null so that the interpreter's final flush is silent too
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except SystemExit as e:
        if isinstance(e.code, str):
            msg = " ".join(e.code.split())
            print(msg if msg.startswith("error:") else f"error: {msg}", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, KeyError, OSError) as e:
        if os.environ.get("TRIVLA_TRACEBACK") == "1":
            raise
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except (RecursionError, MemoryError) as e:  # input that sizes work past what the machine holds
        if os.environ.get("TRIVLA_TRACEBACK") == "1":
            raise
        what = "an input nests too deeply to process" if isinstance(e, RecursionError) else "out of memory"
        print(f"error: {what} ({type(e).__name__}); check the numbers and files given", file=sys.stderr)
        return 2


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
    return run_command(module.main, rest)


if __name__ == "__main__":
    sys.exit(run_command(main))
