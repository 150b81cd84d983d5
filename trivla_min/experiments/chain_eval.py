"""Chains of five instructions in one scene, scored as CALVIN scores them: the average length.

    trivla-min eval-chains --expert --chains 1000                      # the scripted expert
    trivla-min eval-chains --expert --chains 1000 --action-noise 0.3
    trivla-min eval-chains --ckpt runs/policy_chains --chains 100 --out runs/policy_chains/chains
    trivla-min eval-chains --expert --chains 1 --record-rrd runs/chain0.rrd --record-html runs/chain0.html

Protocol (a pure function of the command line):
- chain i is ``chain_tasks.sample_chains(N, seed, "eval")[i]``: its scene seed fixes the jittered
  layout, the symbolic initial state and the hand start; its 5 subtasks were drawn uniformly
  among the valid chains of that state (no two of one fixture). Demonstrations never use these.
- each subtask gets the same step budget (``--budget``, 360 as CALVIN) and its instruction
  (canonical, or ``--instructions heldout``: the held-out paraphrases, round-robin by chain).
  At every step :func:`chain_tasks.judge` recomputes success from the scene; a side effect (any
  other fixture changed its label) or an exhausted budget ends the chain there.
- the agent is reset at every subtask (the policy's action queue is emptied); the expert agent
  is the same loop with ``env.expert_action()`` (plus Gaussian noise on the executed action).

Reported: the average length (mean number of consecutive subtasks completed, 0..5) and success
at lengths 1..5 (fraction of chains completing at least k), each with a 95% bootstrap interval
over chains (2000 resamples, seeded); per subtask: attempts, successes, side effects, steps.
Written to OUT/results.json, OUT/results.md and OUT/chains.jsonl, each atomically; with
``--record FILE.json`` also a result record (kind "chains": the summary and each chain's completed
count, so two agents can be paired on the same chains; figures/results_tables.chains_table).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from trivla_min.core.record import write_record
from trivla_min.core.utils import derive_seed, sha256_file, write_results_dir
from trivla_min.sim.chain_scene import ChainEnv
from trivla_min.sim.chain_tasks import canonical_instruction, heldout_instructions, judge, sample_chains, subtask_starts
from trivla_min.system1.checkpoint import load_policy_with_sources
from trivla_min.viz.chain import ChainRecorder, chain_episode_log, record_rrd
from trivla_min.viz.viser_app import export_html

DEFAULT_BUDGET = 360  # steps per subtask, CALVIN's EP_LEN
PARTIAL = "chains.partial.jsonl"  # OUT/ file of an evaluation in progress (resumed by rerunning it)


class ResumeError(ValueError):
    """OUT holds an unfinished chain evaluation that this command cannot continue."""


class ExpertAgent:
    """The scripted expert (``env.expert_action()``), executed with Gaussian action noise."""

    name = "expert"

    def __init__(self, action_noise: float = 0.0):
        if not 0.0 <= action_noise <= 1.0:
            raise ValueError(f"action noise must be in [0, 1], got {action_noise}")
        self.action_noise = action_noise
        self.last_clean = np.zeros(4, np.float32)  # the expert's action before noise, for labels
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int, new_episode: bool = True) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, env, obs: dict, instruction: str) -> np.ndarray:
        a = self.last_clean = env.expert_action()
        if self.action_noise > 0:
            a = np.clip(a + self.rng.normal(0.0, self.action_noise, 4), -1.0, 1.0).astype(np.float32)
        return a


class PolicyAgent:
    """A trained TriVLA policy (trivla_min.system1.policy), reset at every subtask: a new action
    queue and flow seed; its executed-action history (``action_history``) runs over the whole
    chain, since the chain is one episode in one scene."""

    def __init__(self, policy, name: str = "policy"):
        self.policy, self.name = policy, name

    def reset(self, seed: int, new_episode: bool = True) -> None:
        self.policy.reset(seed=seed, new_episode=new_episode)

    def act(self, env, obs: dict, instruction: str) -> np.ndarray:
        return self.policy.select_action(obs, instruction)


def chain_instructions(chain: dict, instructions: str = "canonical") -> list[str]:
    if instructions == "canonical":
        return [canonical_instruction(s) for s in chain["subtasks"]]
    if instructions == "heldout":
        return [heldout_instructions(s)[(chain["index"] + k) % 2] for k, s in enumerate(chain["subtasks"])]
    raise ValueError(f"instructions must be 'canonical' or 'heldout', got {instructions!r}")


def run_chain(env, agent, chain: dict, budget: int = DEFAULT_BUDGET, instructions: list[str] | None = None,
              on_step=None) -> dict:  # fmt: skip
    """Roll out one chain; returns its record. ``on_step(k, t, obs, action, env)`` is called before
    each step (for recording demonstrations or a viewer log) and sees the observation acted on."""

    instructions = instructions or [canonical_instruction(s) for s in chain["subtasks"]]
    obs, info = env.reset(seed=chain["scene_seed"], initial=chain["initial"])
    results, completed = [], 0
    t0 = time.perf_counter()
    for k, (sub, text) in enumerate(zip(chain["subtasks"], instructions)):
        start = env.symbolic()
        env.set_instruction(text, sub)
        obs = dict(obs, instruction=text)
        agent.reset(derive_seed(chain["scene_seed"], "agent", k), new_episode=k == 0)
        ok, side, steps = False, [], 0
        for t in range(budget):
            action = agent.act(env, obs, text)
            if on_step is not None:
                on_step(k, t, obs, action, env)
            obs, _, _, _, _ = env.step(action)
            steps = t + 1
            ok, side = judge(env, sub, start)
            if ok or side:
                break
        results.append({"subtask": sub, "instruction": text, "success": ok, "side_effects": side, "steps": steps,
                        "reason": "success" if ok else ("side_effect" if side else "budget")})  # fmt: skip
        if not ok:
            break
        completed += 1
    return {"index": chain["index"], "scene_seed": chain["scene_seed"], "initial": chain["initial"],
            "subtasks": chain["subtasks"], "completed": completed, "results": results,
            "seconds": time.perf_counter() - t0}  # fmt: skip


def bootstrap_ci(values: np.ndarray, stat=np.mean, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of ``stat`` over the rows of ``values``."""
    values = np.asarray(values, np.float64)
    if len(values) == 0:
        return 0.0, 0.0
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(n, len(values)))
    stats = np.array([stat(values[i]) for i in idx])
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def summarize(records: list[dict], length: int = 5) -> dict:
    """Average length, success at lengths 1..length (with bootstrap CIs), per-subtask counts."""
    done = np.array([r["completed"] for r in records], dtype=np.float64)
    out = {"chains": len(records), "avg_len": float(done.mean()) if len(done) else 0.0,
           "avg_len_ci95": list(bootstrap_ci(done)), "success_at": {}, "per_subtask": {}}  # fmt: skip
    for k in range(1, length + 1):
        hit = (done >= k).astype(np.float64)
        out["success_at"][str(k)] = {"rate": float(hit.mean()) if len(hit) else 0.0,
                                     "ci95": list(bootstrap_ci(hit, seed=k))}  # fmt: skip
    per: dict[str, dict] = {}
    for r in records:
        for res in r["results"]:
            p = per.setdefault(res["subtask"], {"attempts": 0, "successes": 0, "side_effects": 0, "budget": 0,
                                                "steps_success": []})  # fmt: skip
            p["attempts"] += 1
            p["successes"] += res["success"]
            p["side_effects"] += res["reason"] == "side_effect"
            p["budget"] += res["reason"] == "budget"
            if res["success"]:
                p["steps_success"].append(res["steps"])
    for name in sorted(per):
        p = per[name]
        st = p.pop("steps_success")
        p["success_rate"] = p["successes"] / p["attempts"]
        p["mean_steps_success"] = float(np.mean(st)) if st else None
        p["max_steps_success"] = int(np.max(st)) if st else None
        out["per_subtask"][name] = p
    return out


def markdown(summary: dict, meta: dict) -> str:
    what = summary.get("mode", f"{summary['chains']} evaluation chains")
    lines = [f"# Chain evaluation: {meta['agent']}", "", f"Command: `{meta['command']}`  ",
             f"{what} (seed {meta['seed']}), budget {meta['budget']} steps per subtask, "
             f"instructions {meta['instructions']}, {meta['wall_seconds']:.0f} s", "",
             f"**Average length {summary['avg_len']:.3f}** (95% CI {summary['avg_len_ci95'][0]:.3f}-"
             f"{summary['avg_len_ci95'][1]:.3f})", "", "| tasks completed in a row | 1 | 2 | 3 | 4 | 5 |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    sa = summary["success_at"]
    lines.append("| success | " + " | ".join(f"{sa[k]['rate']:.3f}" for k in sorted(sa)) + " |")
    lines.append(
        "| 95% CI | " + " | ".join(f"{sa[k]['ci95'][0]:.2f}-{sa[k]['ci95'][1]:.2f}" for k in sorted(sa)) + " |"
    )
    lines += ["", "| subtask | attempts | success | side effects | out of budget | mean / max steps |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for name, p in summary["per_subtask"].items():
        steps = "-" if p["mean_steps_success"] is None else f"{p['mean_steps_success']:.0f} / {p['max_steps_success']}"
        lines.append(f"| {name} | {p['attempts']} | {p['success_rate']:.3f} | {p['side_effects']} | {p['budget']} "
                     f"| {steps} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def evaluate_chains(agent, chains: list[dict], budget: int = DEFAULT_BUDGET, instructions: str = "canonical",
                    render: bool = True, image_size: int = 64, progress_every: int | None = None,
                    partial: Path | None = None, settings: dict | None = None) -> tuple[dict, list[dict]]:  # fmt: skip
    """Run ``agent`` on ``chains`` in one env (one process); returns (summary, records). A progress
    line every ``progress_every`` chains (default: a tenth of them, at most every 100; 0: none).

    ``partial``: a JSON-lines file that gets each chain's record as soon as it is done (its first
    line holds ``settings``). A run killed part way and started again with the same settings
    keeps the chains already there and runs the rest: every chain is a function of the agent and
    its scene seed alone (the agent is reseeded from the scene seed at every subtask), so the
    result is the one an uninterrupted run gives. Other settings refuse with an error."""

    if budget < 1:
        raise ValueError(f"budget must be at least 1 step, got {budget}")
    if progress_every is None:
        progress_every = min(100, max(1, len(chains) // 10))
    done, sink = _resume_partial(partial, settings) if partial is not None else ({}, None)
    records = [done[c["index"]] for c in chains if done.get(c["index"], {}).get("scene_seed") == c["scene_seed"]]
    kept = {r["index"] for r in records}
    if records:
        print(f"  resuming: {len(records)}/{len(chains)} chains already evaluated in {partial}", flush=True)
    t0 = time.perf_counter()
    try:
        with ChainEnv(render=render, image_size=image_size) as env:
            for chain in chains:
                if chain["index"] in kept:
                    continue
                records.append(run_chain(env, agent, chain, budget, chain_instructions(chain, instructions)))
                if sink is not None:
                    sink.write(json.dumps(records[-1], sort_keys=True) + "\n")
                    sink.flush()
                    os.fsync(sink.fileno())
                if progress_every and len(records) % progress_every == 0:
                    avg = np.mean([r["completed"] for r in records])
                    print(f"  {len(records)}/{len(chains)} chains, average length {avg:.3f} "
                          f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    finally:
        if sink is not None:
            sink.close()
    order = {c["index"]: i for i, c in enumerate(chains)}
    records.sort(key=lambda r: order[r["index"]])
    return summarize(records), records


def _resume_partial(path: Path, settings: dict | None) -> tuple[dict[int, dict], object]:
    """The chain records of an interrupted run at ``path`` ({index: record}; {} if there is none)
    and the file opened for appending the next ones. A last line cut by a crash is dropped (and cut
    from the file); a file made with other settings is an error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.is_file():
        with open(path, "w") as f:
            f.write(json.dumps({"settings": settings}, sort_keys=True) + "\n")
        return {}, open(path, "a")
    text = path.read_text()
    lines = text.splitlines()
    try:
        head = json.loads(lines[0]) if lines else None
    except json.JSONDecodeError:
        head = None
    if not isinstance(head, dict) or "settings" not in head:
        raise ResumeError(f"{path} is not a chain evaluation in progress; remove it or choose another --out")
    if head["settings"] != settings:
        diff = sorted(k for k in set(head["settings"]) | set(settings or {})
                      if head["settings"].get(k) != (settings or {}).get(k))  # fmt: skip
        raise ResumeError(f"{path} holds an evaluation with other settings ({', '.join(diff)} differ); "
                          f"use another --out, or remove the file to start again")  # fmt: skip
    out = {}
    for line in lines[1:]:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue  # the line being written when the run was killed
        out[r["index"]] = r
    if not text.endswith("\n"):  # drop the cut last line so the next record starts on its own line
        path.write_text(text[: text.rfind("\n") + 1])
    return out, open(path, "a")


def write_results(out: str | Path, summary: dict, records: list[dict], meta: dict) -> str:
    md = markdown(summary, meta)
    write_results_dir(out, "chains.jsonl", records, md, {"meta": meta, **summary})
    return md


def record_first(agent, chain: dict, args: argparse.Namespace, image_size: int) -> list[Path]:
    """Re-run ``chain`` rendered (the expert's runs are not) and record it for the viewers: a rerun
    recording (``args.record_rrd``) and/or a viser page of the 3-D scene (``args.record_html``)."""

    steps = ChainRecorder()
    with ChainEnv(render=True, image_size=image_size) as env:
        record = run_chain(env, agent, chain, args.budget, chain_instructions(chain, args.instructions), steps)
        steps.finish(env)  # the scene after the last action: how the chain ended
    out = []
    if args.record_rrd:
        out.append(record_rrd(steps, record, args.record_rrd))
    if args.record_html:
        out.append(export_html(chain_episode_log(steps, record), args.record_html))
    return out


def run(agent, render: bool, size: int, out: Path, command: str, chains: int = 1000, starts: int | None = None,
        seed: int = 0, budget: int = DEFAULT_BUDGET, instructions: str = "canonical", action_noise: float = 0.0,
        record_rrd: Path | None = None, record_html: Path | None = None,
        record: Path | None = None) -> dict:  # fmt: skip
    """Evaluate ``agent`` on the first ``chains`` evaluation chains (or ``starts`` random starts per
    subtask), write OUT/results.{json,md} and chains.jsonl (and the result record ``record``),
    optionally record the first chain for the viewers."""

    todo = subtask_starts(starts, seed) if starts else sample_chains(chains, seed, "eval")
    t0 = time.perf_counter()
    settings = {"agent": agent.name, "fingerprint": getattr(agent, "fingerprint", None), "seed": seed,
                "budget": budget, "instructions": instructions, "action_noise": action_noise, "render": render,
                "image_size": size, "mode": f"starts {starts}" if starts else "chains"}  # fmt: skip
    partial = Path(out) / PARTIAL
    summary, records = evaluate_chains(agent, todo, budget, instructions, render=render, image_size=size,
                                       partial=partial, settings=settings)  # fmt: skip
    if starts:  # one subtask per "chain": only the per-subtask table means anything
        summary["mode"] = f"{starts} random starts per subtask"
    # chain_seconds: the chains' own time, summed over every run of a resumed evaluation
    meta = {"agent": agent.name, "command": command, "seed": seed, "budget": budget, "instructions": instructions,
            "action_noise": action_noise, "wall_seconds": time.perf_counter() - t0,
            "chain_seconds": sum(r["seconds"] for r in records)}  # fmt: skip
    print(write_results(out, summary, records, meta))
    partial.unlink(missing_ok=True)  # complete: results.json and chains.jsonl hold it now
    print(f"wrote {out}/results.json, results.md, chains.jsonl")
    if record:
        figures = {"meta": meta, **summary, "chain_index": [r["index"] for r in records],
                   "completed": [r["completed"] for r in records]}  # fmt: skip
        print(f"recorded {write_record(record, 'chains', figures, command=command, threads=1)}")
    if record_rrd or record_html:
        ns = argparse.Namespace(budget=budget, instructions=instructions, record_rrd=record_rrd,
                                record_html=record_html)  # fmt: skip
        for path in record_first(agent, todo[0], ns, size):
            print(f"recorded {path}")
    return summary


def policy_agent(ckpt: Path, trace: bool = False):
    """(agent, render, image size) of a trained policy with its System 2/3 re-attached;
    ``trace``: traced inference (TriVLAPolicy.set_tracing: the same actions, lower latency)."""
    if not (Path(ckpt) / "model.json").is_file():
        raise FileNotFoundError(f"no finished policy in {ckpt} (model.json missing)")
    import torch

    torch.set_num_threads(1)
    policy = load_policy_with_sources(str(Path(ckpt).resolve()))
    policy.eval().set_tracing(trace)
    agent = PolicyAgent(policy, name=str(ckpt))
    agent.fingerprint = checkpoint_fingerprint(ckpt)  # a retrained run in the same directory does not resume
    return agent, True, policy.config.image_size


def checkpoint_fingerprint(ckpt: Path) -> str:
    """sha256 over the run's model files (model.json and its weights): their names and hashes."""
    listing = "".join(f"{f.name} {sha256_file(f)}\n" for f in sorted(Path(ckpt).glob("model.*")))
    return hashlib.sha256(listing.encode()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trivla-min eval-chains", description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--expert", action="store_true", help="evaluate the scripted expert (state only, no rendering)")
    g.add_argument("--ckpt", type=Path, help="run directory of train-policy (model.json)")
    p.add_argument("--chains", type=int, default=1000, help="first N of the evaluation chains")
    p.add_argument("--starts", type=int, metavar="N",
                   help="instead of chains: each subtask alone from N random starts (expert statistics)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation chain set")
    p.add_argument("--budget", type=int, default=DEFAULT_BUDGET, help="steps per subtask")
    p.add_argument("--action-noise", type=float, default=0.0, help="expert only: std of executed-action noise")
    p.add_argument("--instructions", default="canonical", choices=["canonical", "heldout"])
    p.add_argument("--out", type=Path, help="results directory (default: runs/chains_<agent>_s<seed>)")
    p.add_argument("--record-rrd", type=Path, help="also record the first chain, rendered, as a rerun .rrd")
    p.add_argument("--record", type=Path, help="also write a result record (results/NAME.json)")
    p.add_argument("--record-html", type=Path,
                   help="also record the first chain as a self-contained viser page of the 3-D scene")  # fmt: skip
    p.add_argument(
        "--trace",
        action="store_true",
        help="traced inference of the policy (the same actions, lower latency; docs/POLICY.md)",
    )
    args = p.parse_args(argv)
    if args.chains < 1 or args.budget < 1:
        print("error: --chains and --budget must be at least 1", file=sys.stderr)
        return 2
    try:
        if args.expert:
            agent, render, size = ExpertAgent(args.action_noise), False, 64
            agent.name = f"expert (action noise {args.action_noise})"
        else:
            agent, render, size = policy_agent(args.ckpt, args.trace)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    command = "trivla-min eval-chains " + " ".join(argv if argv is not None else sys.argv[1:])
    tag = ("expert" if args.expert else args.ckpt.name) + ("_starts" if args.starts else "")
    out = args.out or Path("runs") / f"chains_{tag}_n{args.action_noise}_s{args.seed}"
    try:
        run(agent, render, size, out, command, chains=args.chains, starts=args.starts, seed=args.seed,
            budget=args.budget, instructions=args.instructions, action_noise=args.action_noise,
            record_rrd=args.record_rrd, record_html=args.record_html, record=args.record)  # fmt: skip
    except ResumeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
