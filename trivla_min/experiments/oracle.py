"""Oracle bounds: how much could a PERFECT video prior help System 1 at this size?

TriVLA's System 3 hands System 1 features F_p of a predicted future. Every row of this
repository's Table 4 with System 3 is below policy only (docs/RESULTS.md). Before blaming the
predictor, bound the idea: condition the same System 1 (variant ``s3``: the policy's CNN and
sentence token plus Q_p from the same Video Former) on features of the TRUE future::

    O1   F^v = [E(s^v_{t+4}) ; E(s^v_{t+8}) ; E(s^v_{t+12}) ; E(s^v_{t+16})]        (B, T, C_z, h, w)
         System 3's autoencoder latents of the true future frames of view v, in place of F_p
    O2   F^v = concat_m Interp(V_theta(x_{t_o}, l_emb, s_0)_(m)),
         x_{t_o} = sqrt(abar(t_o)) z_future + sqrt(1 - abar(t_o)) eps                (B, T, C, H_p, W_p)
         the shipped UNet's F_p read from the NOISED TRUE FUTURE instead of pure noise: what the
         readout keeps when the predictor is handed the answer
    O3   F^v = z_lambda = (1 - lambda) z(s^v_t) + lambda z_future                     (B, T, C_z, h, w)
         a dose-response between copying the current frame (lambda = 0) and O1 (lambda = 1);
         the real F_p is placed on this curve by its prediction error (docs/RESULTS.md)

and for System 2::

    S2   Q_vl = LM_{1..k}(E_word(caption(s_t^priv)))                                  (B, L, D)
         the shipped System 2's language model (same layer k) over the TRUE scene caption: the
         task's instruction and the object's and goal's positions in cm, from MetaWorld's
         privileged observation; on top of policy only (--on policy_only) or of the full system
         with the real System 3 (--on full)

The future (and the caption) is privileged by construction: at training it comes from the demonstration
(``DemoWindows``' future frames, the same T and stride as System 3), in closed loop from a
look-ahead (:meth:`trivla_min.sim.env.MetaWorldEnv.expert_lookahead`: save the simulator, roll
the scripted expert forward, render, restore). The policy's own inputs are unchanged: its two
views, its 4-D state and the instruction. These are bounds for a reader, never a policy to ship.

    trivla-min oracle --mode o1 --data data/mt10_30n --video checkpoints/system3 --fraction 0.1 \\
        --steps 2400 --lr 5e-4 --seed 0 --out runs/oracle/o1_f10_s0 --record results/oracle_o1_f10_s0.json

    trivla-min oracle --mode s2 --on policy_only --data data/mt10_30n --vlm checkpoints/system2 \\
        --fraction 0.1 --steps 2400 --lr 5e-4 --seed 0 --out runs/oracle/s2_f10_s0 \\
        --record results/oracle_s2_f10_s0.json

One command trains (resumable: rerun it) and evaluates on the held-out scenes that
``trivla-min eval`` uses (resumable per task), then writes a result record of kind ``oracle``
that ``trivla-min compare`` pairs with the eval records on the same scenes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from trivla_min.core.record import write_record
from trivla_min.core.utils import atomic_write_json, read_json
from trivla_min.data.captions import object_noun, object_position
from trivla_min.data.dataset import DemoDataset, DemoWindows, WindowConfig
from trivla_min.experiments.evaluate import (
    RECORD_KEYS,
    plan_episodes,
    repeats_note,
    run_episode,
    summarize,
    write_results,
)
from trivla_min.sim.env import MetaWorldEnv
from trivla_min.sim.language import canonical_instruction
from trivla_min.sim.scenes import PROTOCOL as SCENE_PROTOCOL
from trivla_min.sim.tasks import resolve_tasks
from trivla_min.system1.checkpoint import policy_from_checkpoint
from trivla_min.system1.policy import video_features
from trivla_min.system1.sources import source_identity, source_overrides
from trivla_min.system1.train import TrainConfig, train
from trivla_min.system2.train import load_vlm
from trivla_min.system3.train import load_video_model
from trivla_min.system3.video import add_noise, interpolate_features

VIDEO_MODES = ("o1", "o2", "o3")
MODES = (*VIDEO_MODES, "s2")
# The System 2 oracle's rows: which encoders System 1 reads when Q_vl is the true caption's tokens
S2_ON = {"policy_only": ("images", "instruction", "vlm"), "full": ("video", "vlm")}
O2_T = 0.5  # noise level of O2's pass: abar(0.5) = 0.49, half signal and half noise (trained on t ~ U(0, 1))


class FutureOracle:
    """A System 3 stand-in that sees the true future (see the module docstring). Call signature
    of a video source for the policy (``features_views``), plus :meth:`features_future` for
    windows whose future is known (training)."""

    def __init__(self, video, mode: str = "o1", blend: float = 1.0):
        if mode not in VIDEO_MODES:
            raise ValueError(f"the video oracle's mode must be one of {VIDEO_MODES}, got {mode!r}")
        if not 0 <= blend <= 1:
            raise ValueError(f"the O3 blend lambda must be in [0, 1], got {blend}")
        self.video, self.mode, self.blend = video.eval(), mode, float(blend)
        cfg = video.cfg
        self.frames, self.stride = cfg.unet.frames, cfg.video_stride
        self.offsets = tuple(self.stride * k for k in range(1, self.frames + 1))
        self.env: MetaWorldEnv | None = None
        g = torch.Generator().manual_seed(cfg.feature_noise_seed + 1)
        self.eps = torch.randn(video.feature_noise.shape, generator=g)  # O2's frozen noise, like x_{t'}

    def feature_dims(self, image_size: int = 64) -> dict:
        """The Video Former's T, C and H_p for these features (trivla_min.system1.sources.source_overrides)."""
        if self.mode == "o2":
            u = self.video.cfg.unet
            return {"frames": u.frames, "feature_channels": u.feature_channels, "feature_size": u.feature_size}
        ae = self.video.cfg.autoencoder
        return {"frames": self.frames, "feature_channels": ae.latent_channels, "feature_size": ae.latent_size}

    def identity(self, video_path) -> dict:
        """What the policy's checkpoint records as its video source (never loadable as a System 3)."""
        options = {"mode": self.mode, "blend": self.blend, "o2_t": O2_T, "offsets": list(self.offsets)}
        return {"kind": "video", "format": "oracle", "path": f"oracle:{self.mode}", "system3": str(Path(video_path)),
                "options": options}  # fmt: skip

    @torch.no_grad()
    def features_future(self, current: torch.Tensor, future: torch.Tensor, texts: list[str]) -> torch.Tensor:
        """current uint8 (B, 3, H, W), future uint8 (B, T, 3, H, W) -> F (B, T, C, h, w)."""
        b, t = future.shape[:2]
        ae = self.video.autoencoder
        z = ae.encode(future.flatten(0, 1))  # (B T, C_z, h, w)
        z_future = z.view(b, t, *z.shape[1:])
        if self.mode == "o1":
            return z_future
        z0 = ae.encode(current)  # (B, C_z, h, w)
        if self.mode == "o3":
            return (1 - self.blend) * z0[:, None].expand_as(z_future) + self.blend * z_future
        ctx, mask = self.video.language(texts)
        tt = torch.full((b,), O2_T)
        x = add_noise(z_future, tt, self.eps.expand_as(z_future))
        blocks = tuple(self.video.cfg.unet.feature_blocks)
        feats = self.video.unet(x, tt, z0, ctx, mask, feature_blocks=blocks)
        return interpolate_features(feats, blocks, self.video.cfg.unet.feature_size)

    # -- closed loop: the future from the simulator ---------------------------------------------

    def bind_env(self, env: MetaWorldEnv) -> None:
        self.env = env

    @torch.no_grad()
    def features_views(self, views: dict[str, torch.Tensor], texts, noise=None) -> dict[str, torch.Tensor]:
        if self.env is None:
            raise RuntimeError("the oracle needs the simulator for its look-ahead: bind_env(env) first")
        if views["static"].shape[0] != 1:
            raise ValueError("the oracle's look-ahead runs one episode at a time (batch 1)")
        ahead = self.env.expert_lookahead(self.offsets)  # {view: (T, H, W, 3)}
        return {v: self.features_future(views[v], torch.from_numpy(ahead[v]).permute(0, 3, 1, 2)[None], list(texts))
                for v in ("static", "wrist")}  # fmt: skip


def scene_caption(task: str, privileged: np.ndarray) -> str:
    """The true scene in words, from MetaWorld's privileged observation (39 floats): the task's
    instruction, the object's and the goal's positions in whole centimetres (world x y z)::

        "pull the drawer open. the drawer handle is at 3 71 9 cm. the goal is at 3 55 9 cm."
    """
    p = np.asarray(privileged, dtype=np.float64)
    if p.shape != (39,) or not np.isfinite(p).all():
        raise ValueError(f"a scene caption needs MetaWorld's 39 finite observation floats, got shape {p.shape}")

    def cm(xyz) -> str:
        return " ".join(str(int(round(100 * float(v)))) for v in xyz)

    return (f"{canonical_instruction(task)}. the {object_noun(task)} is at {cm(object_position(task, p))} cm. "
            f"the goal is at {cm(p[36:39])} cm.")  # fmt: skip


class CaptionOracle:
    """A System 2 stand-in that reads the true scene: Q_vl = h_k of the frozen language model of
    System 2 over the caption of the privileged state (:func:`scene_caption`), text only::

        Q_vl = LM_{1..k}(E_word([CLS] caption(s_t^priv) [SEP]))        (B, L, D)

    the same layer k and width D as the shipped System 2, so System 1 reads it through the same
    projection W. Call signature of a VLM source: ``(static, wrist, instructions) -> (Q_vl, mask)``;
    in closed loop the caption comes from the bound simulator (:meth:`bind_env`)."""

    def __init__(self, vlm):
        self.vlm, self.cfg, self.env = vlm.eval(), vlm.cfg, None

    @torch.no_grad()
    def tokens(self, captions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.vlm.text_states(list(captions), self.cfg.select_layer)

    def identity(self, vlm_path) -> dict:
        return {
            "kind": "vlm",
            "format": "oracle",
            "path": "oracle:s2",
            "system2": str(Path(vlm_path)),
            "options": {"caption": "instruction + object and goal xyz in cm", "select_layer": self.cfg.select_layer},
        }

    def bind_env(self, env: MetaWorldEnv) -> None:
        self.env = env

    def __call__(self, static: torch.Tensor, wrist: torch.Tensor, instructions) -> tuple[torch.Tensor, torch.Tensor]:
        if self.env is None:
            raise RuntimeError("the caption oracle reads the simulator's state: bind_env(env) first")
        text = scene_caption(self.env.task, self.env.privileged()["raw_obs"])
        return self.tokens([text] * static.shape[0])


# ---------------------------------------------------------------------------------------------
# Training: the oracle's features of every window in a condition cache, then System 1 on it
# ---------------------------------------------------------------------------------------------


def build_oracle_cache(windows: DemoWindows, oracle: FutureOracle, out: Path, batch_size: int = 64) -> Path:
    """``out/{F_p_static,F_p_wrist}.npy`` (float16, N windows) and ``cache.json`` (last): the
    layout of :func:`trivla_min.system1.train.build_condition_cache`, read by its CachedWindows."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "cache.json").unlink(missing_ok=True)  # incomplete until rewritten
    n, arrays, t0 = len(windows), {}, time.perf_counter()
    for start in range(0, n, batch_size):
        items = [windows[i] for i in range(start, min(n, start + batch_size))]
        texts = [it["instruction"] for it in items]
        for v in ("static", "wrist"):
            cur = torch.stack([it[v] for it in items])
            fut = torch.stack([it[f"future_{v}"] for it in items])
            f = oracle.features_future(cur, fut, texts).numpy().astype(np.float16)
            key = f"F_p_{v}"
            if key not in arrays:
                arrays[key] = np.lib.format.open_memmap(out / f"{key}.npy", "w+", np.float16, (n, *f.shape[1:]))
            arrays[key][start : start + len(items)] = f
        if (start // batch_size) % 20 == 0:
            print(f"  oracle cache {start + len(items)}/{n} windows, {time.perf_counter() - t0:.0f} s", flush=True)
    for a in arrays.values():
        a.flush()
    atomic_write_json(out / "cache.json", {"windows": n, "keys": sorted(arrays), "dataset": str(windows.data.root),
                                           "meta": {"oracle": oracle.identity("")["options"]}})  # fmt: skip
    return out


def train_oracle(data: Path, video: Path, out: Path, mode: str, blend: float, cfg: TrainConfig):
    """System 1 (variant s3) trained on the oracle's features; resumable (rerun the command)."""
    oracle = FutureOracle(load_video_model(video), mode, blend)
    if cfg.variant != "s3":
        raise ValueError(f"the oracle replaces F_p in the s3 row; got variant {cfg.variant!r}")
    cache = out / "condition_cache"
    if not (cache / "cache.json").is_file() or read_json(cache / "cache.json").get("meta", {}).get("oracle") != \
            oracle.identity("")["options"]:  # fmt: skip
        dataset = DemoDataset(data, episodes_per_task=cfg.episodes_per_task, fraction=cfg.fraction)
        wcfg = WindowConfig(chunk=10, video_frames=oracle.frames, video_stride=oracle.stride)
        print(f"building the oracle's condition cache {cache} ({mode})", flush=True)
        build_oracle_cache(DemoWindows(dataset, wcfg), oracle, cache)
    cfg = dataclasses.replace(cfg, condition_cache=str(cache))
    overrides = {"video_former": oracle.feature_dims()}
    train(data, out, cfg, overrides, source_info={"video": oracle.identity(video)})
    return oracle


def build_caption_cache(windows: DemoWindows, oracle: CaptionOracle, video, out: Path, batch_size: int = 64) -> Path:
    """``out/{Q_vl,Q_vl_mask}.npy`` from the true captions of every window (padded to the longest
    caption, mask False), plus ``F_p_{static,wrist}.npy`` of the real System 3 ``video`` when given
    (the full system's row); the CachedWindows layout, ``cache.json`` written last."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "cache.json").unlink(missing_ok=True)  # incomplete until rewritten
    n, arrays, t0 = len(windows), {}, time.perf_counter()
    captions = [scene_caption(windows[i]["task"], windows[i]["privileged"].numpy()) for i in range(n)]
    longest = max(len(oracle.vlm.tokenizer(c)["input_ids"]) for c in captions)
    for start in range(0, n, batch_size):
        stop = min(n, start + batch_size)
        q, mask = oracle.tokens(captions[start:stop])
        pad = longest - q.shape[1]
        outs = {"Q_vl": torch.nn.functional.pad(q, (0, 0, 0, pad)),
                "Q_vl_mask": torch.nn.functional.pad(mask, (0, pad), value=False)}  # fmt: skip
        if video is not None:
            items = [windows[i] for i in range(start, stop)]
            views = [torch.stack([it[v] for it in items]) for v in ("static", "wrist")]
            outs["F_p_static"], outs["F_p_wrist"] = video_features(video, *views, [it["instruction"] for it in items])
        for key, v in outs.items():
            dtype = np.bool_ if v.dtype == torch.bool else np.float16
            if key not in arrays:
                arrays[key] = np.lib.format.open_memmap(out / f"{key}.npy", "w+", dtype, (n, *v.shape[1:]))
            arrays[key][start:stop] = v.cpu().numpy().astype(dtype)
        if (start // batch_size) % 20 == 0:
            print(f"  caption cache {stop}/{n} windows, {time.perf_counter() - t0:.0f} s", flush=True)
    for a in arrays.values():
        a.flush()
    atomic_write_json(out / "cache.json", {"windows": n, "keys": sorted(arrays), "dataset": str(windows.data.root),
                                           "meta": {"oracle": oracle.identity("")["options"],
                                                    "video": video is not None}})  # fmt: skip
    return out


def train_caption_oracle(data: Path, vlm: Path, video: Path | None, out: Path, on: str, cfg: TrainConfig):
    """System 1 with Q_vl = the true caption's tokens, on top of policy only (its CNN and sentence
    token + Q_vl) or of the full system (Q_vl + the real System 3's Q_p); resumable (rerun)."""
    if on not in S2_ON:
        raise ValueError(f"--on must be one of {sorted(S2_ON)}, got {on!r}")
    if (on == "full") != (video is not None):
        raise ValueError(
            "the System 2 oracle on the full system needs --video (System 3); on policy only it takes none"
        )
    oracle = CaptionOracle(load_vlm(vlm)[0])
    frozen_video = load_video_model(video) if video is not None else None
    cache = out / "condition_cache"
    meta = {"oracle": oracle.identity("")["options"], "video": frozen_video is not None}
    if not (cache / "cache.json").is_file() or read_json(cache / "cache.json").get("meta") != meta:
        dataset = DemoDataset(data, episodes_per_task=cfg.episodes_per_task, fraction=cfg.fraction)
        wcfg = WindowConfig(chunk=10, with_video=False, with_privileged=True)
        print(f"building the caption oracle's condition cache {cache} (on {on})", flush=True)
        build_caption_cache(DemoWindows(dataset, wcfg), oracle, frozen_video, cache)
    variant = "s2s3" if on == "policy_only" else "full"  # encoders set below: the s2s3 row without System 3
    cfg = dataclasses.replace(cfg, variant=variant, condition_cache=str(cache))
    overrides = {"encoders": S2_ON[on], **source_overrides(video=frozen_video, vlm=oracle)}
    info = {"vlm": oracle.identity(vlm)}
    if video is not None:
        info["video"] = source_identity("video", video)
    train(data, out, cfg, overrides, source_info=info)
    return oracle, frozen_video


# ---------------------------------------------------------------------------------------------
# Closed loop on the held-out scenes of trivla-min eval, resumable per task
# ---------------------------------------------------------------------------------------------


def evaluate_oracle(run: Path, oracle, tasks: list[str], episodes: int, seed: int,
                    n_action_steps: int, max_steps: int = 500, video=None) -> tuple[dict, list[dict]]:  # fmt: skip
    """(summary, episodes) of the oracle-conditioned policy; each finished task in run/eval/<task>.json.
    ``oracle``: a FutureOracle (System 3's place) or a CaptionOracle (System 2's; ``video`` then the
    real System 3 of the full system's row, or None)."""
    torch.set_num_threads(1)
    policy = policy_from_checkpoint(run)
    policy.config.n_action_steps = n_action_steps
    if isinstance(oracle, CaptionOracle):
        policy.attach_sources(video=video, vlm=oracle)
    else:
        policy.attach_sources(video=oracle)
    policy.instructions(sorted({p["instruction"] for t in tasks for p in plan_episodes(t, 1, seed)}))
    folder = run / f"eval_e{episodes}_s{seed}_T{n_action_steps}"
    folder.mkdir(parents=True, exist_ok=True)
    weights = hashlib.sha256((run / "model.safetensors").read_bytes()).hexdigest()
    all_eps, t0 = [], time.perf_counter()
    for task in tasks:
        plans = plan_episodes(task, episodes, seed)
        key = {"weights": weights, "plans": plans, "max_steps": max_steps, "n_action_steps": n_action_steps,
               "scene_protocol": SCENE_PROTOCOL, "oracle": oracle.identity("")["options"]}  # fmt: skip
        f = folder / f"{task}.json"
        if f.is_file() and read_json(f).get("key") == json.loads(json.dumps(key)):
            all_eps += read_json(f)["episodes"]
            print(f"  {task}: already evaluated ({f})", flush=True)
            continue
        env = MetaWorldEnv(task, image_size=policy.config.image_size, max_steps=max_steps)
        oracle.bind_env(env)
        eps = []
        try:
            for i, plan in enumerate(plans):
                eps.append(run_episode(env, policy, plan, max_steps))
                print(f"  {task} episode {i + 1}/{len(plans)}: {'success' if eps[-1]['success'] else 'fail'} "
                      f"in {eps[-1]['steps']} steps ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
        finally:
            env.close()
        atomic_write_json(f, {"key": key, "episodes": eps})
        all_eps += eps
    return summarize(all_eps, {}), all_eps


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trivla-min oracle", description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=MODES, required=True)
    p.add_argument("--blend", type=float, default=1.0, help="O3's lambda (0 = copy s_t, 1 = the true future)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument(
        "--video",
        type=Path,
        help="o1-o3: the System 3 whose autoencoder / UNet the oracle uses; "
        "s2 --on full: the real System 3 beside the caption oracle",
    )
    p.add_argument("--vlm", type=Path, help="s2: the System 2 whose language model reads the true caption")
    p.add_argument(
        "--on",
        default="policy_only",
        choices=sorted(S2_ON),
        help="s2: the row the caption oracle joins (policy only, or the full system)",
    )
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--fraction", type=float)
    p.add_argument("--steps", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--preset", default="cpu", choices=("tiny", "cpu"), help="the policy's training preset")
    p.add_argument("--suite", default="mt10")
    p.add_argument("--tasks", help="comma-separated tasks instead of --suite")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--episodes-per-task", type=int, default=25)
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--n-action-steps", type=int, default=5)
    p.add_argument("--record", type=Path, help="result record (kind oracle) to write")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.record is not None and args.record.suffix != ".json":
        raise ValueError(f"--record takes a .json path, got {args.record}")
    if args.mode != "o3" and args.blend != 1.0:
        raise ValueError("--blend is O3's lambda; drop it for --mode o1 / o2 / s2")
    if args.mode == "s2" and args.vlm is None:
        raise ValueError("--mode s2 needs --vlm (the System 2 whose language model reads the caption)")
    if args.mode != "s2" and (args.video is None or args.vlm is not None):
        raise ValueError(f"--mode {args.mode} needs --video (System 3) and takes no --vlm")
    torch.set_num_threads(1)
    given = {k: v for k, v in dict(steps=args.steps, lr=args.lr).items() if v is not None}
    cfg = TrainConfig.preset(args.preset, variant="s3", fraction=args.fraction, seed=args.seed, **given)
    t0 = time.perf_counter()
    video = None
    if args.mode == "s2":
        oracle, video = train_caption_oracle(args.data, args.vlm, args.video, args.out, args.on, cfg)
    else:
        oracle = train_oracle(args.data, args.video, args.out, args.mode, args.blend, cfg)
    t_train = time.perf_counter() - t0
    tasks = resolve_tasks(None if args.tasks else args.suite, args.tasks)
    summary, episodes = evaluate_oracle(args.out, oracle, tasks, args.episodes_per_task, args.eval_seed,
                                        args.n_action_steps, args.max_steps, video=video)  # fmt: skip
    command = "trivla-min oracle " + " ".join(argv if argv is not None else sys.argv[1:])
    meta = {"ckpt": str(args.out), "command": command, "tasks": tasks, "episodes_per_task": args.episodes_per_task,
            "seed": args.eval_seed, "max_steps": args.max_steps, "n_action_steps": args.n_action_steps,
            "instructions": "canonical", "train_seed": args.seed, "note": repeats_note(args.episodes_per_task),
            "scenes": "heldout",
            "scene_protocol": SCENE_PROTOCOL,
            "oracle": oracle.identity(args.vlm if args.mode == "s2" else args.video),
            "on": args.on if args.mode == "s2" else "s3",
            "train_seconds_this_call": t_train, "wall_seconds": time.perf_counter() - t0,
            "episode_seconds": sum(e["seconds"] for e in episodes)}  # fmt: skip
    print(write_results(args.out / "eval_results", summary, episodes, meta))
    if args.record is not None:
        figures = {"meta": meta, **summary, "episodes": [{k: e[k] for k in RECORD_KEYS} for e in episodes]}
        print(f"recorded {write_record(args.record, 'oracle', figures, command, threads=1)}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    from trivla_min.cli import run_command

    sys.exit(run_command(main))
