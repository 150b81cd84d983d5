"""``python -m trivla_min.bench render``: the cost of seeing.

1. Two 64x64 views per step on the same scene and the same actions, rendered (a) through this
   layer (one ``mujoco.Renderer`` per env, shadows, multisampling and reflections off) and (b)
   through MetaWorld's default path (``render_mode="rgb_array"``, gymnasium's MujocoRenderer at
   default quality, switching its camera between the two views). Physics is excluded from both.
2. Demonstration generation, end to end, in frames per second with 1 and 2 workers.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from trivla_min.bench import add_record_arg, record
from trivla_min.core.machine import machine_info
from trivla_min.core.utils import percentiles_ms, print_json_line
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.sim.tasks import resolve_tasks
from trivla_min.sim.variations import mt1


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 4)).astype(np.float32)


def time_layer(task: str, size: int, steps: int) -> dict:
    with MetaWorldEnv(task, image_size=size) as env:
        env.reset(variation=0)
        samples = []
        for a in _actions(steps):
            env._env.step(a)  # physics only, outside the timed region
            t0 = time.perf_counter()
            env.render_view(env.config.static_camera)
            env.render_view(env.config.wrist_camera)
            samples.append(time.perf_counter() - t0)
    return percentiles_ms(samples[3:])


def time_default(task: str, size: int, steps: int, static_camera: str = "corner3") -> dict:
    import mujoco

    variations = mt1(task)  # the same 50 variations the layer uses (MT1 with VARIATION_SEED)
    env = variations.train_classes[f"{task}-v3"](
        render_mode="rgb_array", width=size, height=size, camera_name=static_camera
    )
    env.set_task(variations.train_tasks[0])
    env.reset()
    renderer = env.mujoco_renderer
    cams = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in (static_camera, "gripperPOV")]
    samples = []
    try:
        for a in _actions(steps):
            env.step(a)
            t0 = time.perf_counter()
            for cid in cams:
                renderer.camera_id = cid
                env.render()
            samples.append(time.perf_counter() - t0)
    finally:
        env.close()
    return percentiles_ms(samples[3:])


def generation_fps(workers: int, tasks: str, episodes: int) -> dict:
    from data_tools.make_demos import dataset_spec, generate

    with tempfile.TemporaryDirectory() as tmp:
        spec = dataset_spec(resolve_tasks(tasks=tasks), episodes)
        t0 = time.perf_counter()
        index = generate(Path(tmp) / "d", spec, workers=workers, log=lambda *_: None, quiet=True)
        wall = time.perf_counter() - t0
    return {"workers": workers, "frames": index["num_steps"], "seconds": wall, "fps": index["num_steps"] / wall}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trivla_min.bench render", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="drawer-open")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--gen-tasks", default="reach,drawer-open")
    p.add_argument("--gen-episodes", type=int, default=6, help="episodes per task for the fps measurement")
    p.add_argument("--skip-generation", action="store_true")
    add_record_arg(p)
    args = p.parse_args(argv)

    ours = time_layer(args.task, args.size, args.steps)
    default = time_default(args.task, args.size, args.steps)
    ratio = default["p50_ms"] / ours["p50_ms"]
    print(f"two {args.size}x{args.size} views per step, task {args.task}, {args.steps} steps (p50 / p90):")
    print(f"  this layer          {ours['p50_ms']:7.2f} / {ours['p90_ms']:7.2f} ms")
    print(f"  metaworld default   {default['p50_ms']:7.2f} / {default['p90_ms']:7.2f} ms")
    print(f"  speed-up (p50)      {ratio:7.1f}x")
    result = {
        "bench": "render",
        "task": args.task,
        "image_size": args.size,
        "layer_ms": ours,
        "default_ms": default,
        "speedup_p50": ratio,
        "machine": machine_info(),
    }
    if not args.skip_generation:
        gen = [generation_fps(w, args.gen_tasks, args.gen_episodes) for w in (1, 2)]
        for g in gen:
            print(f"  demo generation, {g['workers']} worker(s): {g['fps']:6.1f} frames/s "
                  f"({g['frames']} frames in {g['seconds']:.1f} s)")  # fmt: skip
        result["generation"] = gen
    result["load_average"] = os.getloadavg()[0]
    print_json_line(result)
    record(args.record, "render", result, argv, threads=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
