"""Regression snapshots: small deterministic outputs of the three systems at the tiny presets.

    python scripts/make_snapshots.py [--out tests/fixtures/snapshots.npz]

:func:`compute` builds every model from a seed (``torch.manual_seed``, one torch thread), runs it
on fixed seeded inputs and returns {key: array}; ``tests/test_snapshots.py`` imports the same
function and compares the result with the fixture written here, so that a refactor (modules
moved, trainers unified) can show that it changed no number. What is snapshotted:

- System 1: an action chunk (``predict_action_chunk``, seeded noise) and the flow-matching loss
  of a fixed batch (the trainer's ``step_draws`` for shifts, noise and times) for every variant:
  ``policy_only``, and ``s3`` / ``s2s3`` / ``full`` on seed-initialised tiny System 2/3 modules;
- System 3: the one-step features F_p and ``diffusion_loss`` of a seed-initialised tiny model;
- System 2: Q_vl and its mask from the tiny preset (a random 2-layer BERT) and from the tiny
  vision side on the pretrained MiniLM; the SigLIP loss of each caption fact on a fixed batch;
- the three trainers, a few steps each on a one-task, two-episode dataset made here: the logged
  losses and a checksum of the trained weights (``train-video``, ``train-vlm``, ``train-policy``);
- closed loop: the actions, states and success of one ``reach`` episode of the trained policy
  (``evaluate.run_episode``, 15 steps).

The adaLN-Zero gates of the action head and the zero-initialised cross-attention and temporal
outputs of the video UNet make a freshly built model ignore most of its inputs, so the
seed-initialised policies and video model get a seeded perturbation of every parameter
(:func:`perturb`, in the order of sorted parameter names) before they are run.

Everything temporary (the dataset, the runs) lives in a temporary directory removed at the end;
``compute`` takes about 30 s on one thread.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
import torch.nn.functional as F

# ---------------------------------------------------------------------------------------------
# Every import from the package, in one block (a refactor that moves modules updates these lines)
# ---------------------------------------------------------------------------------------------
import trivla_min
from data_tools.make_demos import main as make_demos
from trivla_min.core.utils import read_jsonl
from trivla_min.data.captions import CLAUSE_FACTS
from trivla_min.data.dataset import Normalizer
from trivla_min.experiments.evaluate import plan_episodes, run_episode
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.system1.checkpoint import policy_from_checkpoint, source_overrides
from trivla_min.system1.policy import PolicyConfig, TriVLAPolicy
from trivla_min.system1.train import TrainConfig, step_draws
from trivla_min.system1.train import train as train_policy
from trivla_min.system2.train import ClauseBank, SigLIPHead, VLMTrainConfig, load_frames, siglip_loss
from trivla_min.system2.train import train as train_vlm
from trivla_min.system2.vlm import VLM, VLMConfig
from trivla_min.system3.train import VideoTrainConfig, train_video
from trivla_min.system3.video import VideoConfig, VideoModel, diffusion_loss

# ---------------------------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "snapshots.npz"
TEXTS = ["move the gripper to the goal", "push the puck to the goal on the table"]  # two lengths: masks matter
VARIANTS = ("policy_only", "s3", "s2s3", "full")
EVAL_STEPS = 15

DESCRIPTIONS = {
    **{
        f"policy.{v}.chunk": f"{v} policy, seeded init + perturb: predict_action_chunk (H, 4) after reset(seed=5)"
        for v in VARIANTS
    },
    **{
        f"policy.{v}.loss": f"{v} policy: flow-matching loss of a fixed batch of 4 (train mode, step_draws seed 7)"
        for v in VARIANTS
    },
    "video.F_p": "System 3 tiny, seeded init + perturb: features() of 2 fixed images and TEXTS (B, T, C, H_p, W_p)",
    "video.diffusion_loss": "System 3 tiny: video.diffusion_loss on fixed latents, generator seed 3",
    "vlm.tiny.Q_vl": "System 2 tiny preset (random 2-layer BERT), seeded init: Q_vl of 2 fixed view pairs + TEXTS",
    "vlm.tiny.mask": "System 2 tiny preset: the Q_vl mask (B, N) bool",
    "vlm.minilm.Q_vl": "System 2 tiny vision side on the pretrained MiniLM cut at layer 2: Q_vl of 1 view pair",
    "vlm.minilm.mask": "System 2 tiny vision on MiniLM: the Q_vl mask (1, N) bool",
    "vlm.siglip_loss": "System 2 tiny + SigLIPHead, seeded init: siglip_loss per fact (CLAUSE_FACTS order) on the "
    "first 8 training frames of the dataset",
    "train.video.losses": "train_video, tiny preset, 2 + 2 steps: logged losses (ae 0, ae 1, unet 0, unet 1)",
    "train.video.weights": "train_video: [sum, sum |w|, sum w^2] over the finished model's float tensors",
    "train.video.F_p": "train_video: features() of the trained model on the fixed images and TEXTS",
    "train.vlm.losses": "train-vlm, tiny preset, 2 steps: per logged step [loss, loss_<fact> in CLAUSE_FACTS order]",
    "train.vlm.retrieval": "train-vlm: held-out retrieval [top1, top5, fact_<f> in CLAUSE_FACTS order]",
    "train.vlm.weights": "train-vlm: [sum, sum |w|, sum w^2] over the trained VLM's and head's float tensors",
    "train.policy.losses": "train-policy, tiny preset, policy_only, 4 steps, log_every 1: logged losses",
    "train.policy.weights": "train-policy: [sum, sum |w|, sum w^2] over the saved EMA policy's float tensors",
    "eval.actions": f"run_episode, reach, plan_episodes(seed 0)[0], max_steps {EVAL_STEPS}: actions of the trained "
    "policy loaded from its checkpoint",
    "eval.states": "run_episode: the observation state the policy saw at each step",
    "eval.success": "run_episode: the success flag",
    "eval.steps": "run_episode: [steps, chunks]",
}


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def perturb(module: torch.nn.Module, seed: int, std: float = 0.05) -> torch.nn.Module:
    """Add N(0, std^2) to every float parameter, drawn in the order of sorted parameter names
    (a refactor that registers submodules in another order draws the same numbers)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in sorted(module.named_parameters()):
            if p.dtype.is_floating_point:
                p.add_(torch.randn(p.shape, generator=g) * std)
    return module


def checksum(state: dict) -> np.ndarray:
    """[sum, sum |w|, sum w^2] (float64) over the float tensors of a state dict: independent of key
    names and order, so moved modules keep it."""
    ts = [v.detach().double().flatten() for v in state.values() if torch.is_tensor(v) and v.dtype.is_floating_point]
    w = torch.cat(ts)
    return np.array([w.sum().item(), w.abs().sum().item(), w.pow(2).sum().item()], np.float64)


def views(b: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two fixed uint8 views (B, 3, 64, 64) from a seeded generator."""
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randint(0, 256, (b, 3, 64, 64), generator=g, dtype=torch.uint8) for _ in range(2))


def observation(seed: int) -> dict:
    """A fixed policy observation: two HWC uint8 views and a float32 state."""
    rng = np.random.default_rng(seed)
    return {
        "static": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "state": rng.uniform(-0.5, 0.5, 4).astype(np.float32),
    }


def policy_batch(b: int, seed: int) -> dict:
    """A fixed training batch of b windows (normalised state and actions, as DemoWindows gives)."""
    g = torch.Generator().manual_seed(seed)
    static, wrist = views(b, seed + 1)
    return {
        "static": static,
        "wrist": wrist,
        "state": torch.rand(b, 4, generator=g) * 2 - 1,
        "actions": torch.rand(b, 10, 4, generator=g) * 2 - 1,
        "action_mask": torch.arange(10)[None].expand(b, 10) < torch.tensor([10, 10, 7, 4])[:b, None],
        "instruction": [TEXTS[i % 2] for i in range(b)],
    }


def _quiet():
    return contextlib.redirect_stdout(io.StringIO())


# ---------------------------------------------------------------------------------------------
# The snapshots
# ---------------------------------------------------------------------------------------------


def _systems_2_3(out: dict) -> tuple[VideoModel, VLM]:
    """Seed-initialised tiny System 3 and System 2; their snapshots go into ``out``."""
    static, wrist = views(2, seed=11)

    torch.manual_seed(0)
    video = perturb(VideoModel(VideoConfig.preset("tiny")), seed=100).eval()
    out["video.F_p"] = video.features(static, TEXTS).numpy()
    with torch.no_grad():
        ctx, mask = video.language(TEXTS)
        z0 = video.autoencoder.encode(static)
        g = torch.Generator().manual_seed(3)
        x0 = torch.randn((2, *video.feature_noise.shape), generator=g)
        out["video.diffusion_loss"] = np.array(diffusion_loss(video.unet, x0, z0, ctx, mask, generator=g).item())

    torch.manual_seed(0)
    vlm = VLM(VLMConfig.preset("tiny")).eval()
    with torch.no_grad():
        q, m = vlm(static, wrist, TEXTS)
    out["vlm.tiny.Q_vl"], out["vlm.tiny.mask"] = q.numpy(), m.numpy()

    torch.manual_seed(0)
    minilm = VLM(VLMConfig.preset("tiny", lm="minilm", lm_width=384, lm_layers=6, lm_heads=12, select_layer=2))
    with torch.no_grad():
        q, m = minilm.eval()(static[1:], wrist[1:], TEXTS[1:])
    out["vlm.minilm.Q_vl"], out["vlm.minilm.mask"] = q.numpy(), m.numpy()
    return video, vlm


def _policies(out: dict, video: VideoModel, vlm: VLM) -> None:
    """Chunk and loss of every variant; s3 / s2s3 / full on the seed-initialised System 2/3."""
    sized = source_overrides(video, vlm, image_size=64)
    norm_state = Normalizer(np.array([-0.5, 0.3, 0.0, -1.0], np.float32), np.array([0.5, 0.9, 0.3, 1.0], np.float32))
    # actions narrower than [-1, 1], so that un-normalised chunks are rarely clipped (a clipped value hides a change)
    norm_action = Normalizer(
        np.array([-0.2, -0.3, -0.1, -0.25], np.float32), np.array([0.2, 0.1, 0.3, 0.25], np.float32)
    )
    for i, variant in enumerate(VARIANTS):
        overrides = {} if variant == "policy_only" else sized
        torch.manual_seed(0)
        policy = TriVLAPolicy(PolicyConfig.preset("tiny", variant=variant, **overrides))
        perturb(policy, seed=200 + i)
        policy.set_normalizers(norm_state, norm_action)
        if variant != "policy_only":
            policy.attach_sources(video=video, vlm=vlm)
        policy.eval()
        policy.reset(seed=5)
        out[f"policy.{variant}.chunk"] = policy.predict_action_chunk(observation(seed=1), TEXTS[0])
        policy.train()
        batch = policy_batch(4, seed=21)
        batch.update(step_draws(policy.config, 4, seed=7))
        policy.generator.manual_seed(9)
        with torch.no_grad():
            out[f"policy.{variant}.loss"] = np.array(policy(batch).item())


def _siglip(out: dict, data: Path) -> None:
    """SigLIP loss per fact, as train-vlm computes it, on the first 8 training frames."""
    frames, _ = load_frames(data, VLMTrainConfig.preset("tiny").heldout_fraction, image_size=64)
    torch.manual_seed(0)
    vlm = VLM(VLMConfig.preset("tiny"))
    head = SigLIPHead(vlm.cfg.lm_width)
    vlm.train()
    idx = torch.arange(8)
    with torch.no_grad():
        bank = ClauseBank(vlm, frames.tasks)
        labels = bank.labels(frames.facts)
        z = head.image_embedding(vlm, frames.static[idx], frames.wrist[idx])
        logits = head.logits(z, bank, torch.as_tensor(frames.task)[idx])
        losses = [siglip_loss(lg.float(), F.one_hot(labels[f][idx], lg.shape[1]).bool())
                  for f, lg in zip(CLAUSE_FACTS, logits)]  # fmt: skip
    out["vlm.siglip_loss"] = np.array([v.item() for v in losses])


def _trainers(out: dict, data: Path, runs: Path) -> TriVLAPolicy:
    """A few steps of each trainer: logged losses and weight checksums. Returns the trained policy."""
    static, _ = views(2, seed=11)
    cfg = VideoTrainConfig.preset("tiny", ae_steps=2, unet_steps=2)
    model = train_video(data, cfg, runs / "video", log_every=1, verbose=False)
    rows = [r for r in read_jsonl(runs / "video" / "metrics.jsonl") if "loss" in r]
    out["train.video.losses"] = np.array([r["loss"] for r in rows])
    out["train.video.weights"] = checksum(model.state_dict())
    out["train.video.F_p"] = model.features(static, TEXTS).numpy()

    vcfg = VLMTrainConfig.preset("tiny", steps=2, eval_every=2, save_every=2)
    vlm, head, metrics = train_vlm(data, vcfg, runs / "vlm", log_every=1)
    rows = [r for r in read_jsonl(runs / "vlm" / "metrics.jsonl") if "loss" in r]
    out["train.vlm.losses"] = np.array([[r["loss"], *(r[f"loss_{f}"] for f in CLAUSE_FACTS)] for r in rows])
    out["train.vlm.retrieval"] = np.array(
        [metrics["top1"], metrics["top5"], *(metrics[f"fact_{f}"] for f in CLAUSE_FACTS)]
    )
    out["train.vlm.weights"] = checksum({**vlm.state_dict(), **{f"head.{k}": v for k, v in head.state_dict().items()}})

    policy = train_policy(data, runs / "policy", TrainConfig.preset("tiny", steps=4, log_every=1), quiet=True)
    out["train.policy.losses"] = np.array([r["loss"] for r in read_jsonl(runs / "policy" / "metrics.jsonl")])
    out["train.policy.weights"] = checksum(policy.state_dict())
    return policy_from_checkpoint(runs / "policy")


def _episode(out: dict, policy: TriVLAPolicy) -> None:
    """One closed-loop reach episode; the policy's select_action is wrapped to record what it saw and did."""
    actions, states = [], []
    select = policy.select_action

    def recording(obs, instruction=None):
        a = select(obs, instruction)
        actions.append(np.array(a, np.float32))
        states.append(np.array(obs["state"], np.float32))
        return a

    policy.select_action = recording
    plan = plan_episodes("reach", 1, seed=0)[0]
    env = MetaWorldEnv("reach", image_size=policy.config.image_size, max_steps=EVAL_STEPS)
    try:
        r = run_episode(env, policy, plan, EVAL_STEPS)
    finally:
        env.close()
    out["eval.actions"], out["eval.states"] = np.stack(actions), np.stack(states)
    out["eval.success"] = np.array(bool(r["success"]))
    out["eval.steps"] = np.array([r["steps"], r["chunks"]], np.int64)


def compute() -> dict[str, np.ndarray]:
    """Every snapshot, {key: array}; keys and meanings in ``DESCRIPTIONS``. One torch thread; the
    caller's thread count and global random states (torch, NumPy, random) are restored afterwards."""
    threads = torch.get_num_threads()
    states = torch.random.get_rng_state(), np.random.get_state(), random.getstate()  # noqa: NPY002
    torch.set_num_threads(1)
    out: dict[str, np.ndarray] = {}
    try:
        with tempfile.TemporaryDirectory(prefix="trivla_snapshots_") as tmp, _quiet():
            tmp = Path(tmp)
            video, vlm = _systems_2_3(out)
            _policies(out, video, vlm)
            data = tmp / "demos"
            rc = make_demos(["--tasks", "reach", "--episodes-per-task", "2", "--out", str(data), "--workers", "1"])
            if rc != 0:
                raise RuntimeError(f"make_demos failed with exit code {rc}")
            _siglip(out, data)
            policy = _trainers(out, data, tmp / "runs")
            _episode(out, policy)
    finally:
        torch.set_num_threads(threads)
        torch.random.set_rng_state(states[0])
        np.random.set_state(states[1])  # noqa: NPY002 - the trainers seed the legacy global generator
        random.setstate(states[2])
    missing = sorted(set(DESCRIPTIONS) ^ set(out))
    if missing:
        raise RuntimeError(f"snapshot keys and DESCRIPTIONS differ: {missing}")
    return {k: np.asarray(out[k]) for k in sorted(out)}


def source_tree() -> dict:
    """Where the package was imported from, and that tree's commit (and whether tracked files differ from it)."""
    tree = Path(trivla_min.__file__).resolve().parent.parent

    def git(*args):
        r = subprocess.run(["git", "-C", str(tree), *args], capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else None

    tools = Path(sys.modules[make_demos.__module__].__file__).resolve().parent.parent
    if tools != tree:
        raise RuntimeError(f"trivla_min comes from {tree} but data_tools from {tools}: set PYTHONPATH to one tree")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {
        "tree": str(tree),
        "commit": git("rev-parse", "HEAD"),
        "dirty": bool(status) if status is not None else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the .npz to write (a .json of metadata beside it)")
    a = p.parse_args(argv)
    tree = source_tree()
    t0 = time.perf_counter()
    arrays = compute()
    seconds = time.perf_counter() - t0
    a.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(a.out, **arrays)
    meta = {
        **tree,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "torch_threads": 1,
        "compute_seconds": round(seconds, 1),
        "arrays": {
            k: {"shape": list(v.shape), "dtype": str(v.dtype), "what": DESCRIPTIONS[k]} for k, v in arrays.items()
        },
    }
    a.out.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    print(
        f"wrote {a.out} ({a.out.stat().st_size / 1024:.1f} KiB, {len(arrays)} arrays) and {a.out.with_suffix('.json')}"
    )
    print(f"package from {meta['tree']} at commit {meta['commit']}{' (dirty)' if meta['dirty'] else ''}; "
          f"torch {meta['torch']}; compute() took {seconds:.1f} s")  # fmt: skip
    for k, v in arrays.items():
        print(f"  {k:<24} {str(v.dtype):<8} {tuple(v.shape)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
