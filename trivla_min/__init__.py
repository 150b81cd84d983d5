"""trivla-min: TriVLA's three systems, small enough to train and evaluate on a laptop CPU.

The package, by system (each subpackage's docstring lists its modules):

    core/         what all share: image convention, timestep embedding, atomic files, records
    sim/          MetaWorld with two views and state only, tasks, instructions, evaluation scenes
    data/         demonstrations on disk (ours and LeRobot v3), captions, episode logs
    system2/      the VLM: Q_vl, its pretraining and probes                   (paper: System 2)
    system3/      the video diffusion model: F_p in one step, training, probes (paper: System 3)
    system1/      the policy: Video Former, DiT action head, flow matching    (paper: System 1)
    experiments/  evaluation, statistics, Table 4 ablation, chains, pretraining, reproduce
    viz/          rerun and viser viewers
    bench/        latency benchmarks (python -m trivla_min.bench NAME)
    cli.py        the trivla-min command

Dependencies point downwards in that list's spirit: core <- sim, data <- system2, system3 <-
system1 <- experiments; viz and bench use any of them, nothing below imports them.
Importing the package is cheap: submodules load torch or mujoco only when imported.
"""

import os

# Headless MuJoCo rendering (EGL) unless the user chose a backend: mujoco reads MUJOCO_GL when it is
# first imported, and a module that imports mujoco before trivla_min.sim.env (viz.viser_app does)
# would otherwise bind GLFW and fail to render without a display.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
