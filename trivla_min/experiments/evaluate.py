"""Closed-loop MetaWorld evaluation of a trained policy on held-out variations.

    trivla-min eval --ckpt runs/policy_only --suite mt10 --episodes-per-task 10 --seed 0
    trivla-min eval --ckpt RUN --tasks reach,drawer-open --episodes-per-task 4 --seed 1 \\
        --instructions paraphrases.json --out runs/eval_para
    trivla-min eval --ckpt runs/s2s3 --suite mt10     # re-attaches the System 2/3 runs it recorded

Protocol (a pure function of the command line):
- episode i of a task runs scene ``eval_scenes(task)[i % 50]`` (trivla_min.sim.scenes: MetaWorld's
  held-out variations 40-49 that are disjoint from training, then fresh seeded placements, ids
  50-99, checked disjoint from training; never in any demonstration) with episode seed
  ``derive_seed(seed, task, i)``, which also seeds the policy's flow noise. Up to 50 episodes
  per task, every episode is a distinct scene; beyond that the scenes repeat with new seeds, and
  since MetaWorld is deterministic given the scene, a repeat differs only through the policy's
  noise. ``trivla-min compare`` (trivla_min.experiments.stats) averages repeats per scene before its
  bootstrap over scenes and training seeds, and pairs two variants on the same scenes.
- ``--scenes validation --data DIR``: the training variations (0-39) that none of DIR's
  demonstrations used, instead of the held-out scenes, about 10 per task for a 30-per-task
  dataset: scenes of the training distribution that the policies trained on DIR (or a fraction
  of it) never saw, for choosing settings (the training budget) without looking at the
  held-out scenes the results are reported on.
- instruction: the canonical one, or with ``--instructions FILE.json`` ({task: [phrasing, ...]})
  the phrasings round-robin over episodes (phrasing ``i % len``); ``--instructions heldout``
  uses the two paraphrases per task that no demonstration was labelled with.
- success: the first step at which ``info["success"]`` is True ends the episode as a success;
  otherwise the episode runs ``--max-steps`` (MetaWorld's 500) and fails.
- the policy executes ``n_action_steps`` actions of each chunk of H = 10, then re-plans.

Reported (printed, and written to OUT/results.json, OUT/results.md, OUT/episodes.jsonl):
success per task and per difficulty group (trivla_min.sim.tasks.DIFFICULTY) with 95% Wilson
intervals, the mean over tasks, episode lengths, and latency p50/p90 of each encoder, the
head and the whole chunk, measured inside the workers (one torch thread each). Episodes run in 2
worker processes (spawn) by default, one job per episode, each printing a line when it ends.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from trivla_min.core.checkpoints import load_checkpoint, verify_if_shipped
from trivla_min.core.distributed import add_runtime_args, resolve_device
from trivla_min.core.outputs import check_output_dir, check_output_file, check_record_path, json_with
from trivla_min.core.record import write_record
from trivla_min.core.utils import (
    atomic_write_json,
    default_out_dir,
    derive_seed,
    percentiles_ms,
    read_json,
    sha256_file,
    spawn_pool,
    write_results_dir,
)
from trivla_min.data.dataset import demo_variations
from trivla_min.experiments import chain_eval
from trivla_min.experiments.lerobot_policy import LeRobotPolicy, is_lerobot_policy
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.sim.language import canonical_instruction, heldout_instructions
from trivla_min.sim.scenes import N_EVAL_SCENES, eval_scenes
from trivla_min.sim.scenes import PROTOCOL as SCENE_PROTOCOL
from trivla_min.sim.tasks import DIFFICULTY, canonical_task_name, resolve_tasks
from trivla_min.sim.variations import TRAIN_VARIATIONS
from trivla_min.system1.checkpoint import CHECKPOINT_KIND, load_policy_with_sources, policy_from_checkpoint


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a proportion (well-behaved at 0 and n, unlike p +- z se)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def plan_episodes(task: str, episodes: int, seed: int, phrasings: list[str] | None = None,
                  scenes: list[int] | None = None) -> list[dict]:  # fmt: skip
    """(variation, seed, instruction) of each episode of a task; see the module docstring.
    ``scenes``: the variations to cycle through (default: the held-out ``eval_scenes``)."""

    phrasings = phrasings or [canonical_instruction(task)]
    scenes = eval_scenes(task) if scenes is None else scenes
    return [
        {
            "task": task,
            "episode": i,
            "variation": int(scenes[i % len(scenes)]),
            "seed": derive_seed(seed, task, i),
            "instruction": phrasings[i % len(phrasings)],
        }
        for i in range(episodes)
    ]


# ---------------------------------------------------------------------------------------------
# Workers
# ---------------------------------------------------------------------------------------------

_POLICY = {}


def _load_policy(
    ckpt: str, n_action_steps: int | None, video: str | None = None, vlm: str | None = None, device: str = "cpu",
    dtype: str = "float32", trace: bool = False,
):  # fmt: skip
    """The checkpoint's policy with its frozen System 2/3 re-attached (recorded runs, or overrides),
    on ``device``, computing in ``dtype`` (bfloat16 = autocast; trivla_min.core.distributed);
    ``trace``: traced inference (DeployedPolicy.set_tracing: the same actions, less overhead)."""

    key = (ckpt, n_action_steps, video, vlm, device, dtype, trace)
    if key not in _POLICY and is_lerobot_policy(ckpt):  # LeRobot's policy, in LeRobot's Python
        if video is not None or vlm is not None or device != "cpu" or dtype != "float32" or trace:
            raise ValueError("a LeRobot policy takes no --video/--vlm/--trace and runs on the CPU in float32")
        _POLICY.clear()
        _POLICY[key] = LeRobotPolicy(ckpt, n_action_steps)
    if key not in _POLICY:
        _POLICY.clear()
        policy = load_policy_with_sources(ckpt, video=video, vlm=vlm, device=device, dtype=dtype)
        policy.compute_dtype = dtype
        if n_action_steps is not None:
            if not 1 <= n_action_steps <= policy.config.head["chunk"]:
                raise ValueError(f"--n-action-steps must be in 1..{policy.config.head['chunk']}, got {n_action_steps}")
            policy.config.n_action_steps = n_action_steps
        policy.eval()  # inference paths are under torch.no_grad(); no global grad switch
        policy.set_tracing(trace)
        _POLICY[key] = policy
    return _POLICY[key]


def run_episode(env, policy, plan: dict, max_steps: int, log=None) -> dict:
    """One closed-loop episode; returns its record. ``log``: an EpisodeLog to append to."""
    obs, _ = env.reset(variation=plan["variation"], seed=plan["seed"], instruction=plan["instruction"])
    policy.reset(seed=plan["seed"])
    success, steps, chunks = False, 0, 0
    digest = hashlib.sha256()  # of every executed action: two runs of an episode agree exactly or not
    t0 = time.perf_counter()
    for t in range(max_steps):
        new_chunk = not policy._queue
        action = policy.select_action(obs, plan["instruction"])
        chunks += new_chunk
        digest.update(np.asarray(action, dtype=np.float32).tobytes())
        sim = env.sim_state() if log is not None else None
        # the views only where the policy re-plans next (or a log keeps every frame): the same actions
        next_obs, _, _, truncated, info = env.step(action, render=log is not None or not policy._queue)
        if log is not None:
            chunk = None
            if new_chunk:  # the chunk just predicted: executed part + the rest, for the viewers
                chunk = np.concatenate([[action], np.asarray(policy._queue)], 0) if policy._queue else action[None]
            log.append(obs, action, success=info["success"], sim_state=sim, chunk=chunk)
        obs, steps = next_obs, t + 1
        if info["success"]:
            success = True
            break
        if truncated:
            break
    return dict(plan, success=success, steps=steps, chunks=chunks, actions_sha256=digest.hexdigest()[:16],
                seconds=time.perf_counter() - t0)  # fmt: skip


def validation_scenes(data: str | Path, tasks: list[str]) -> dict[str, list[int]]:
    """{task: training variations (0-39) that no demonstration of ``data`` used} (module docstring)."""

    used = demo_variations(data)
    missing = [t for t in tasks if t not in used]
    if missing:
        raise ValueError(f"--scenes validation: {data} has no demonstrations of {missing}")
    out = {t: sorted(set(TRAIN_VARIATIONS) - set(used[t])) for t in tasks}
    empty = [t for t, v in out.items() if not v]
    if empty:
        raise ValueError(f"--scenes validation: {data}'s demonstrations of {empty} used every training variation")
    return out


def _worker(job: dict) -> dict:
    import torch

    torch.set_num_threads(1)

    policy = _load_policy(job["ckpt"], job["n_action_steps"], job.get("video"), job.get("vlm"),
                          job.get("device", "cpu"), job.get("dtype", "float32"), job.get("trace", False))  # fmt: skip
    if "instruction" in policy.config.encoders:  # load MiniLM and embed before timing
        policy.instructions(sorted({p["instruction"] for p in job["plans"]}))
    policy.timer.clear()
    policy.timer.enabled = True
    records, log = [], None
    keep = job.get("keep_env", False)  # a pool worker keeps its env for the next episode job of the task
    env = _kept_env(job, policy.config.image_size) if keep else MetaWorldEnv(
        job["task"], image_size=policy.config.image_size, max_steps=job["max_steps"])  # fmt: skip
    try:
        for plan in job["plans"]:
            if job["record"] and plan["episode"] == 0:
                from trivla_min.data.episode_log import EpisodeLog

                log = EpisodeLog(task=plan["task"], instruction=plan["instruction"], variation=plan["variation"],
                                 source="eval", meta={"ckpt": job["ckpt"], "seed": plan["seed"]})  # fmt: skip
                records.append(run_episode(env, policy, plan, job["max_steps"], log))
            else:
                records.append(run_episode(env, policy, plan, job["max_steps"]))
            _progress(job, records[-1])
    finally:
        if not keep:
            env.close()
    timings = {k: list(v) for k, v in policy.timer.samples.items()}
    policy.timer.enabled = False
    return {"task": job["task"], "episodes": records, "timings": timings, "log": log,
            "seconds": sum(r["seconds"] for r in records)}  # fmt: skip


_ENV = {}  # this worker's envs, most recently used last
KEPT_ENVS = 10  # an MT10 evaluation's tasks; each env holds its model, data and a small renderer


def _kept_env(job: dict, image_size: int) -> MetaWorldEnv:
    """This worker's env of the job's task, made once and kept (making one costs about a second, a
    reset does not, and an episode's simulation does not depend on what the env ran before: every
    reset restores the scene): several evaluations whose episodes share a pool switch tasks often."""
    key = (job["task"], image_size, job["max_steps"])
    env = _ENV.pop(key, None)
    if env is None:
        while len(_ENV) >= KEPT_ENVS:  # the least recently used goes
            _ENV.pop(next(iter(_ENV))).close()
        env = MetaWorldEnv(job["task"], image_size=image_size, max_steps=job["max_steps"])
    _ENV[key] = env
    return env


def _progress(job: dict, e: dict) -> None:
    """One line per finished episode, printed by the process that ran it."""
    n, outcome = job.get("n_episodes", len(job["plans"])), "success" if e["success"] else "failure"
    print(f"  {job.get('label', '')}{e['task']} episode {e['episode'] + 1}/{n}: {outcome} after {e['steps']} steps, "
          f"{e['seconds']:.1f} s", flush=True)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Resume: one finished task per file, so a killed evaluation restarted by the same command
# runs only the tasks it had not finished
# ---------------------------------------------------------------------------------------------


def task_key(job: dict) -> dict:
    """What makes a task's finished episodes valid for a rerun: the policy's weights (hash), the
    System 2/3 overrides, the episode plans (scenes, seeds, phrasings) and the run settings."""

    return {"model_sha256": sha256_file(Path(job["ckpt"]) / "model.safetensors"), "plans": job["plans"],
            **{k: job.get(k) for k in ("max_steps", "n_action_steps", "video", "vlm", "dtype")},
            "scene_protocol": SCENE_PROTOCOL}  # fmt: skip


def _load_done(resume: Path, job: dict) -> dict | None:
    """The task's finished result under ``resume`` if it is this job's, else None (it reruns)."""
    f = resume / f"{job['task']}.json"
    if not f.is_file():
        return None
    try:
        r = read_json(f, what="finished evaluation task")
    except ValueError as e:
        print(f"  {f}: unreadable ({e}); running the task again", flush=True)
        return None
    if r.get("key") != task_key(job):
        print(f"  {f} holds another evaluation of {job['task']} (other weights, scenes or settings); "
              "running the task again", flush=True)  # fmt: skip
        return None
    return {"task": job["task"], "episodes": r["episodes"], "timings": r["timings"], "log": None,
            "seconds": r["seconds"], "resumed": True}  # fmt: skip


def _save_done(resume: Path, job: dict, r: dict) -> None:
    resume.mkdir(parents=True, exist_ok=True)
    atomic_write_json(resume / f"{job['task']}.json", {"key": task_key(job), "episodes": r["episodes"],
                                                        "timings": r["timings"], "seconds": r["seconds"]})  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Summary
# ---------------------------------------------------------------------------------------------


def summarize(episodes: list[dict], timings: dict[str, list[float]]) -> dict:
    """Success per task and difficulty group (Wilson 95% CIs), lengths, latency percentiles."""

    def group(eps: list[dict]) -> dict:
        k, n = sum(e["success"] for e in eps), len(eps)
        lo, hi = wilson_interval(k, n)
        ok = [e["steps"] for e in eps if e["success"]]
        return {
            "successes": k,
            "episodes": n,
            "success_rate": k / n if n else 0.0,
            "ci95": [lo, hi],
            "mean_steps": float(np.mean([e["steps"] for e in eps])) if eps else 0.0,
            "mean_steps_success": float(np.mean(ok)) if ok else None,
        }

    tasks = sorted({e["task"] for e in episodes}, key=lambda t: [e["task"] for e in episodes].index(t))
    per_task = {t: group([e for e in episodes if e["task"] == t]) for t in tasks}
    per_group = {}
    for g in ("easy", "middle", "hard"):
        eps = [e for e in episodes if DIFFICULTY[e["task"]] == g]
        if eps:
            per_group[g] = dict(group(eps), tasks=len({e["task"] for e in eps}))
    overall = group(episodes)
    overall["mean_over_tasks"] = float(np.mean([v["success_rate"] for v in per_task.values()]))
    latency = {k: percentiles_ms(v) for k, v in sorted(timings.items()) if v}
    return {"overall": overall, "per_task": per_task, "per_difficulty": per_group, "latency_ms": latency}


def markdown(summary: dict, meta: dict) -> str:
    o = summary["overall"]
    lines = [
        f"# Closed-loop evaluation: {meta['ckpt']}",
        "",
        f"Command: `{meta['command']}`  ",
        f"{meta['episodes_per_task']} episodes per task on held-out scenes (trivla_min.sim.scenes; "
        f"seed {meta['seed']}, "
        f"n_action_steps {meta['n_action_steps']}, max {meta['max_steps']} steps); {meta['note']}",
        "",
        "| task | group | success | 95% CI | mean steps (successes) |",
        "|---|---|---|---|---|",
    ]
    for t, v in summary["per_task"].items():
        ms = "-" if v["mean_steps_success"] is None else f"{v['mean_steps_success']:.0f}"
        lines.append(f"| {t} | {DIFFICULTY[t]} | {v['successes']}/{v['episodes']} = {v['success_rate']:.2f} | "
                     f"{v['ci95'][0]:.2f}-{v['ci95'][1]:.2f} | {ms} |")  # fmt: skip
    for g, v in summary["per_difficulty"].items():
        lines.append(f"| **{g}** ({v['tasks']} tasks) | | {v['successes']}/{v['episodes']} = {v['success_rate']:.2f} | "
                     f"{v['ci95'][0]:.2f}-{v['ci95'][1]:.2f} | |")  # fmt: skip
    lines.append(f"| **mean over tasks** | | {o['mean_over_tasks']:.3f} ({o['successes']}/{o['episodes']}) | "
                 f"{o['ci95'][0]:.2f}-{o['ci95'][1]:.2f} | |")  # fmt: skip
    lines += ["", "Latency per call, one torch thread per worker (2 workers share the 2 cores):", "",
              "| part | p50 ms | p90 ms | calls |", "|---|---|---|---|"]  # fmt: skip
    for k, v in summary["latency_ms"].items():
        lines.append(f"| {k} | {v['p50_ms']:.2f} | {v['p90_ms']:.2f} | {v['n']} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------------


def evaluate(
    ckpt: str | Path,
    tasks: list[str],
    episodes_per_task: int,
    seed: int = 0,
    instructions: dict | None = None,
    max_steps: int = 500,
    workers: int = 2,
    n_action_steps: int | None = None,
    record_first: bool = False,
    video: str | Path | None = None,
    vlm: str | Path | None = None,
    device: str = "cpu",
    dtype: str = "float32",
    resume: str | Path | None = None,
    trace: bool = False,
    scenes: dict[str, list[int]] | None = None,
) -> tuple[dict, list[dict], object]:
    """Run the protocol; returns (summary, episode records, EpisodeLog of the first episode or None).

    ``video`` / ``vlm``: System 3 / 2 run directories overriding those recorded in an s3 / s2s3
    checkpoint (by default the recorded ones are re-attached). ``resume``: a directory where each
    finished task is written (``<task>.json``, atomically) and from which a rerun takes the tasks
    already done with the same weights, scenes and settings (``task_key``); the summary then
    mixes latencies measured in both runs. ``trace``: traced inference (the same actions, so not
    part of ``task_key``; the latencies are lower). ``scenes``: {task: variations} instead of the
    held-out scenes (:func:`validation_scenes`)."""
    jobs = plan_jobs(ckpt, tasks, episodes_per_task, seed, instructions, max_steps, n_action_steps, record_first,
                     video, vlm, device, dtype, trace, scenes)  # fmt: skip
    return _run_jobs(jobs, workers, None if resume is None else Path(resume)).results()


def plan_jobs(
    ckpt: str | Path, tasks: list[str], episodes_per_task: int, seed: int = 0, instructions: dict | None = None,
    max_steps: int = 500, n_action_steps: int | None = None, record_first: bool = False,
    video: str | Path | None = None, vlm: str | Path | None = None, device: str = "cpu", dtype: str = "float32",
    trace: bool = False, scenes: dict[str, list[int]] | None = None, check: bool = True, label: str = "",
) -> list[dict]:  # fmt: skip
    """The jobs of :func:`evaluate`, one per task (its arguments); ``check``: load the policy here
    first, so that a missing System 2/3 run fails now, clearly. ``label`` prefixes progress lines."""
    if episodes_per_task < 1:
        raise ValueError(f"episodes per task must be >= 1, got {episodes_per_task}")
    if not 1 <= max_steps <= 500:
        raise ValueError(f"max steps must be in 1..500 (MetaWorld's limit), got {max_steps}")
    ckpt = str(Path(ckpt).resolve())
    if not (Path(ckpt) / "model.json").is_file() and not is_lerobot_policy(ckpt):
        raise FileNotFoundError(f"no finished policy in {ckpt} (model.json missing): train it with train-policy "
                                "(or give a LeRobot pretrained_model directory)")  # fmt: skip
    video, vlm = (str(Path(v).resolve()) if v is not None else None for v in (video, vlm))
    if check:
        _POLICY.clear()  # load afresh: fail here, clearly, if a recorded System 2/3 run is missing now
        _load_policy(ckpt, n_action_steps, video, vlm, device, dtype, trace)
    jobs = []
    for j, task in enumerate(tasks):
        phr = (instructions or {}).get(task)
        plans = plan_episodes(task, episodes_per_task, seed, phr, None if scenes is None else scenes[task])
        jobs.append({"ckpt": ckpt, "task": task, "max_steps": max_steps, "n_action_steps": n_action_steps,
                     "plans": plans, "record": record_first and j == 0, "video": video, "vlm": vlm,
                     "device": device, "dtype": dtype, "trace": trace, "label": label})  # fmt: skip
    return jobs


class Evaluation:
    """The task jobs of one evaluation, run whole (one process) or as one job per episode (a pool:
    the episodes of all tasks, or of several evaluations, balance over the workers), and their
    results gathered per task; with ``resume``, the tasks finished there are taken from there and
    each task is saved there when its last episode is in."""

    def __init__(self, jobs: list[dict], resume: Path | None = None):
        self.jobs, self.resume, self.t0 = jobs, resume, time.perf_counter()
        self.by_task = {j["task"]: j for j in jobs}
        self.done = {}
        if resume is not None:
            self.done = {j["task"]: r for j in jobs if not j["record"] and (r := _load_done(resume, j)) is not None}
            if self.done:
                print(f"  resuming: {len(self.done)} of {len(jobs)} tasks already evaluated in {resume}", flush=True)
        self.parts = {j["task"]: [] for j in jobs if j["task"] not in self.done}

    def task_jobs(self) -> list[dict]:
        return [j for j in self.jobs if j["task"] in self.parts]

    def episode_jobs(self) -> list[dict]:
        """One job per episode still to run (they share the task's key: ``task_key`` of its job)."""
        return [dict(j, plans=[p], n_episodes=len(j["plans"]), keep_env=True) for j in self.task_jobs()
                for p in j["plans"]]  # fmt: skip

    def add(self, r: dict) -> None:
        """A :func:`_worker` result (a whole task, or some of its episodes)."""
        task, job = r["task"], self.by_task[r["task"]]
        self.parts[task].append(r)
        if sum(len(p["episodes"]) for p in self.parts[task]) < len(job["plans"]):
            return
        parts = sorted(self.parts.pop(task), key=lambda p: p["episodes"][0]["episode"])
        timings = {}
        for p in parts:
            for k, v in p["timings"].items():
                timings.setdefault(k, []).extend(v)
        merged = {"task": task, "episodes": [e for p in parts for e in p["episodes"]], "timings": timings,
                  "log": next((p["log"] for p in parts if p["log"] is not None), None),
                  "seconds": sum(p["seconds"] for p in parts)}  # fmt: skip
        if self.resume is not None:
            _save_done(self.resume, job, merged)
        k = sum(e["success"] for e in merged["episodes"])
        print(f"  {job.get('label', '')}{task:<24} {k}/{len(merged['episodes'])} successes  "
              f"({time.perf_counter() - self.t0:.0f} s)", flush=True)  # fmt: skip
        self.done[task] = merged

    @property
    def complete(self) -> bool:
        return not self.parts

    def results(self) -> tuple[dict, list[dict], object]:
        """(summary, episode records in task and episode order, EpisodeLog of the first or None)."""
        results = [self.done[j["task"]] for j in self.jobs]
        episodes = [e for r in results for e in r["episodes"]]
        timings: dict[str, list[float]] = {}
        for r in results:
            for k, v in r["timings"].items():
                timings.setdefault(k, []).extend(v)
        log = next((r["log"] for r in results if r["log"] is not None), None)
        return summarize(episodes, timings), episodes, log


def _run_jobs(jobs: list[dict], workers: int, resume: Path | None) -> Evaluation:
    """Every job run: in this process, a task at a time, with ``workers`` <= 1; else one job per
    episode in ``workers`` processes (the same episodes, seeds and results: tests/test_ablation_parallel.py)."""
    ev = Evaluation(jobs, resume)
    todo = ev.episode_jobs() if workers > 1 else []
    if len(todo) <= 1:
        for job in ev.task_jobs():
            ev.add(_worker(job))
        return ev
    with spawn_pool(min(workers, len(todo))) as pool:  # also safe when called from a chapter script
        for r in pool.imap_unordered(_worker, todo):
            ev.add(r)
        pool.close()  # let the workers exit on their own (terminate() on exit leaks their semaphores)
        pool.join()
    return ev


def write_results(out: str | Path, summary: dict, episodes: list[dict], meta: dict) -> str:
    """OUT/results.json ({"meta": ..., **summary}), OUT/episodes.jsonl and OUT/results.md, each
    written atomically; returns the Markdown."""
    md = markdown(summary, meta)
    write_results_dir(out, "episodes.jsonl", episodes, md, {"meta": meta, **summary})
    return md


def repeats_note(episodes_per_task: int, scenes: dict[str, list[int]] | None = None) -> str:
    if scenes is not None:
        fewest = min(len(v) for v in scenes.values())
        repeat = "" if episodes_per_task <= fewest else ", repeating with new seeds where a task has fewer"
        return f"validation scenes: training variations no demonstration used ({fewest}+ per task{repeat})"
    if episodes_per_task > N_EVAL_SCENES:
        return (
            f"the {N_EVAL_SCENES} held-out scenes repeat with new seeds, so repeats differ only by the policy's "
            "flow noise (trivla-min compare averages them per scene)"
        )
    return "each episode a distinct held-out scene"


def _load_instructions(path: Path, tasks: list[str]) -> dict:
    """{task: [phrasing, ...]} from a JSON file; the word ``heldout`` means the two paraphrases
    per task never used in training (trivla_min.sim.language.heldout_instructions)."""
    if str(path) == "heldout" and not path.exists():
        return {t: list(heldout_instructions(t)) for t in tasks}
    table = read_json(path, what="instructions file")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: expected a JSON object {{task: [phrasing, ...]}}")
    out = {}
    for key, phr in table.items():
        try:
            task = canonical_task_name(key)  # 'reach-v3' (MetaWorld's own name) is 'reach'
        except KeyError as e:
            raise ValueError(f"{path}: {e.args[0]}") from None
        if task in out:
            raise ValueError(f"{path}: task {task!r} is listed twice")
        if not isinstance(phr, list) or not phr or not all(isinstance(p, str) and p.strip() for p in phr):
            raise ValueError(f"{path}: entry {key!r} must be a non-empty list of non-empty strings, got {phr!r}")
        out[task] = phr
    unknown = sorted(set(out) - set(tasks))
    if unknown:
        raise ValueError(f"{path}: tasks {unknown} are not being evaluated (tasks: {tasks})")
    if not out:  # else the canonical instructions would run under the file's name
        raise ValueError(
            f"{path} gives no task an instruction (an empty object): list {{task: [phrasing, ...]}} for the tasks "
            f"evaluated ({tasks}), or leave --instructions out for the canonical ones"
        )
    return out


def instructions_used(path: Path | None, table: dict | None, tasks: list[str]) -> str:
    """What the record says ran: "canonical", the file, or the file and the tasks it left canonical."""
    if path is None:
        return "canonical"
    rest = [t for t in tasks if t not in (table or {})]
    return str(path) + (f" (canonical for {rest})" if rest else "")


def _viewers():
    """The recording functions, or a clear error if the viewer modules are missing."""
    try:
        from trivla_min.viz.rerun_log import record_rrd
        from trivla_min.viz.viser_app import export_html
    except ImportError as e:
        raise RuntimeError(f"viewers not installed ({e}); --record-rrd / --record-html need them") from e
    return record_rrd, export_html


def _eval_chains(args, argv) -> int:
    """``eval --suite chains``: the first ``--episodes-per-task`` evaluation chains
    (trivla_min.experiments.chain_eval)."""

    if args.instructions is not None and str(args.instructions) not in ("heldout",):
        raise ValueError("--suite chains takes --instructions heldout or none (its phrasings are templated)")
    if args.record is not None:  # before the chains run
        check_record_path(args.record, "chains", force=args.force)
    agent, render, size = chain_eval.policy_agent(args.ckpt, args.trace)
    out = args.out or default_out_dir() / f"chains_{args.ckpt.name}_s{args.seed}"
    command = "trivla-min eval " + " ".join(argv if argv is not None else sys.argv[1:])
    phrasing = "heldout" if args.instructions else "canonical"
    chain_eval.run(agent, render, size, out, command, chains=args.episodes_per_task, seed=args.seed,
                   instructions=phrasing, record_rrd=args.record_rrd, record_html=args.record_html,
                   record=args.record)  # fmt: skip
    return 0


def _train_seed(ckpt: Path) -> int | None:
    """The training seed recorded in a policy checkpoint (None for an older one)."""

    if is_lerobot_policy(ckpt):  # lerobot-train writes its whole config beside the model
        f = Path(ckpt) / "train_config.json"
        return read_json(f, what="LeRobot train config").get("seed") if f.is_file() else None
    return ((read_json(Path(ckpt) / "model.json", what="policy checkpoint").get("extra") or {}).get("train_config")
            or {}).get("seed")  # fmt: skip


def _sources_used(ckpt: Path, video: Path | None, vlm: Path | None) -> dict:
    """{kind: resolved run directory} of the System 2/3 runs the evaluated policy ran with."""

    if is_lerobot_policy(ckpt):
        return {}
    _, cfg, extra = load_checkpoint(ckpt, CHECKPOINT_KIND)
    recorded = {k: v["path"] for k, v in (extra.get("sources") or {}).items()}
    given = {k: str(Path(v).resolve()) for k, v in (("video", video), ("vlm", vlm)) if v is not None}
    return {k: v for k, v in {**recorded, **given}.items() if k in cfg["encoders"]}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trivla-min eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, type=Path,
                   help="train-policy run directory (model.json), or a LeRobot pretrained_model directory")  # fmt: skip
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--suite", help="mt10, mt50, easy, middle, hard, or chains (the long-horizon set, docs/CHAINS.md)")
    g.add_argument("--tasks", help="comma-separated task names")
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--instructions", type=Path,
                   help="JSON {task: [phrasing, ...]}, or heldout (unseen paraphrases)")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--workers", type=int, default=2, help="worker processes (spawn), one torch thread each")
    p.add_argument("--n-action-steps", type=int, help="override the policy's re-planning interval")
    p.add_argument("--record-rrd", type=Path, help="record the first episode as a rerun .rrd")
    p.add_argument("--record-html", type=Path, help="record the first episode as a viser HTML page")
    p.add_argument("--out", type=Path, help="results directory (default: CKPT/eval_<tasks>_s<seed>)")
    p.add_argument(
        "--record", type=Path, help="also write a result record (trivla_min.core.record), e.g. results/X.json"
    )
    p.add_argument("--video", type=Path,
                   help="System 3 (run or diffusers SVD dir) overriding the checkpoint's own")  # fmt: skip
    p.add_argument("--vlm", type=Path,
                   help="System 2 (run or SmolVLM/Idefics3 dir) overriding the checkpoint's own")  # fmt: skip
    p.add_argument(
        "--scenes",
        default="heldout",
        choices=["heldout", "validation"],
        help="held-out scenes (the results), or validation: training variations --data never used",
    )
    p.add_argument("--data", type=Path, help="with --scenes validation: the policy's dataset")
    p.add_argument("--force", action="store_true", help="let --record replace a file that is not an eval record")
    p.add_argument("--trace", action="store_true",
                   help="traced inference: head, Video Former and System 2/3 as frozen TorchScript graphs "
                        "(the same actions, lower latency; docs/POLICY.md)")  # fmt: skip
    add_runtime_args(p)
    return p


MAX_EPISODES_PER_TASK = 1000  # 20 repeats of each of the 50 held-out scenes
MAX_WORKERS = 64
EVAL_FILES = {"results.json": json_with("meta", "overall", "per_task"), "results.md": lambda p: p.is_file(),
              "episodes.jsonl": lambda p: p.is_file()}  # what an evaluation writes in --out  # fmt: skip


def check_outputs(args, out: Path) -> None:
    """Refuse, before any work, an output that would overwrite what this evaluation did not make:
    ``--out`` (a dataset, a checkpoint, another program's results.json), ``--record`` (anything
    but an eval record, unless --force), ``--record-rrd`` / ``--record-html`` (trivla_min.core.outputs)."""
    check_output_dir(out, "an evaluation's results", own=EVAL_FILES)
    if args.record is not None:
        check_record_path(args.record, "chains" if args.suite == "chains" else "eval", force=args.force)
    if args.record_rrd is not None:
        check_output_file(args.record_rrd, ".rrd", "--record-rrd")
    if args.record_html is not None:
        check_output_file(args.record_html, ".html", "--record-html")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.suite == "chains":  # the long-horizon chain set: episodes per task = chains evaluated
        return _eval_chains(args, argv)
    try:
        for flag, value in (("--workers", args.workers), ("--episodes-per-task", args.episodes_per_task),
                            ("--max-steps", args.max_steps), ("--n-action-steps", args.n_action_steps)):  # fmt: skip
            if value is not None and value < 1:
                raise ValueError(f"{flag} must be at least 1, got {value}")
        for flag, value, most in (
            ("--episodes-per-task", args.episodes_per_task, MAX_EPISODES_PER_TASK),
            ("--workers", args.workers, MAX_WORKERS),
            ("--max-steps", args.max_steps, 500),
        ):
            if value > most:  # stated maxima: the evaluation's time is sized by them
                raise ValueError(f"{flag} must be at most {most}, got {value}")
        device = str(resolve_device(args.device))  # spawned workers get the resolved name
        tasks = resolve_tasks(args.suite, args.tasks)
        instructions = _load_instructions(args.instructions, tasks) if args.instructions else None
        if (args.scenes == "validation") != (args.data is not None):
            raise ValueError("--scenes validation needs --data (the dataset whose unused training variations to use)")
        scenes = validation_scenes(args.data, tasks) if args.data is not None else None
        recorders = _viewers() if (args.record_rrd or args.record_html) else None
        name = args.suite or ("-".join(tasks) if len(tasks) <= 3 else f"{len(tasks)}tasks")
        out = args.out or args.ckpt / f"eval_{name}_s{args.seed}"
        if args.out is None and verify_if_shipped(args.ckpt) is not None:  # a shipped folder stays as listed
            out = default_out_dir() / f"eval_{args.ckpt.name}_{name}_s{args.seed}"
        check_outputs(args, out)  # every output path, before the evaluation runs
    except (KeyError, ValueError, RuntimeError, OSError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) and e.args else e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        summary, episodes, log = evaluate(args.ckpt, tasks, args.episodes_per_task, args.seed, instructions,
                                          args.max_steps, args.workers, args.n_action_steps, recorders is not None,
                                          video=args.video, vlm=args.vlm, device=device, dtype=args.dtype,
                                          resume=out / "tasks", trace=args.trace, scenes=scenes)  # fmt: skip
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0

    _write(args, argv, out, tasks, summary, episodes, wall, scenes, instructions)
    if recorders is not None and log is not None:
        record_rrd, export_html = recorders
        if args.record_rrd:
            print(f"recorded {record_rrd(log, args.record_rrd)}")
        if args.record_html:
            print(f"recorded {export_html(log, args.record_html)}")
    print(f"wrote {out}/results.json, results.md, episodes.jsonl ({wall:.0f} s)")
    return 0


def _write(args, argv, out: Path, tasks: list[str], summary: dict, episodes: list[dict], wall: float,
           scenes: dict | None = None, instructions: dict | None = None) -> None:  # fmt: skip
    """results.{json,md} and episodes.jsonl in ``out`` (and the ``--record`` file) with what made them."""
    n_steps = args.n_action_steps or (LeRobotPolicy(args.ckpt) if is_lerobot_policy(args.ckpt) else
                                      policy_from_checkpoint(args.ckpt)).config.n_action_steps  # fmt: skip
    note = repeats_note(args.episodes_per_task, scenes)
    command = "trivla-min eval " + " ".join(argv if argv is not None else sys.argv[1:])
    meta = {"ckpt": str(args.ckpt), "command": command,
            "episodes_per_task": args.episodes_per_task, "seed": args.seed, "max_steps": args.max_steps,
            "n_action_steps": n_steps, "note": note, "tasks": tasks, "wall_seconds": wall, "workers": args.workers,
            "episode_seconds": sum(e["seconds"] for e in episodes),
            "instructions": instructions_used(args.instructions, instructions, tasks),
            "train_seed": _train_seed(args.ckpt), "scene_protocol": SCENE_PROTOCOL, "trace": args.trace,
            "scenes": "heldout" if scenes is None else f"validation ({args.data})",
            "sources": _sources_used(args.ckpt, args.video, args.vlm)}  # fmt: skip
    md = write_results(out, summary, episodes, meta)
    print(md)
    if args.record:
        threads = 1 if args.workers > 1 else None  # each worker process runs one torch thread
        rec = eval_record(args.record, meta, summary, episodes, command, threads=threads, force=args.force)
        print(f"recorded {rec}")


RECORD_KEYS = ("task", "episode", "variation", "seed", "instruction", "success", "steps")  # per episode


def eval_record(path: str | Path, meta: dict, summary: dict, episodes: list[dict], command: str,
                threads: int | None = None, force: bool = False) -> Path:  # fmt: skip
    """The result record of one evaluation (``--record``): its meta, summary and every episode."""
    figures = {"meta": meta, **summary, "episodes": [{k: e[k] for k in RECORD_KEYS} for e in episodes]}
    return write_record(path, "eval", figures, command, threads=threads, force=force)


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
