"""Regenerate docs/img/rerun.png and docs/img/viser.png: real screenshots of both viewers.

    python figures/viewer_screenshots.py [--data data/mt10_dev] [--task pick-place] [--episode 0]
    python figures/viewer_screenshots.py --chain 0     # docs/img/chain_rerun.png, chain_viser.png
    python figures/viewer_screenshots.py --strip 0     # docs/img/chains.png (no browser needed)

With ``--chain I`` the picture is evaluation chain I (trivla_min.sim.chain_tasks) run by the
scripted expert in the composed scene, as ``trivla-min eval-chains --record-rrd / --record-html``
records it: the instruction changes on rerun's timeline and the 3-D chain scene in viser. With
``--strip I`` it is the static camera's view at the start of each of chain I's subtasks and at its
end, side by side (MuJoCo's own renderer, about a minute).

One demonstration episode is recorded with trivla_min.viz.rerun_log and exported with
trivla_min.viz.viser_app. There is no trained policy in these pictures: the orange "predicted" paths
are the expert's own next 10 actions, taken every 10 steps (what a perfect chunk predictor would
show). Needs Debian's chromium; the rerun web viewer (``rerun --web-viewer``) and the viser page
are both rendered with software WebGL in headless Chromium and captured with the DevTools
protocol (trivla_min.viz.screenshot.screenshot_url). Takes about 2 minutes.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from trivla_min.data.dataset import DemoDataset
from trivla_min.data.episode_log import EpisodeLog, chunk_to_ee_path
from trivla_min.viz.rerun_log import record_rrd
from trivla_min.viz.screenshot import screenshot_html, screenshot_url
from trivla_min.viz.viser_app import export_html, free_port

MAX_BYTES = 200_000


def save_small(src: Path, dst: Path, width: int) -> None:
    """Resize to ``width`` and quantise to 256 colours until the PNG is under MAX_BYTES."""
    img = Image.open(src).convert("RGB")
    dst.parent.mkdir(parents=True, exist_ok=True)
    while True:
        h = round(img.height * width / img.width)
        small = img.resize((width, h), Image.LANCZOS).quantize(colors=256, method=Image.MEDIANCUT)
        small.save(dst, optimize=True)
        if dst.stat().st_size < MAX_BYTES or width < 400:
            break
        width = int(width * 0.85)
    print(f"{dst}: {small.size[0]}x{small.size[1]}, {dst.stat().st_size / 1000:.0f} KB")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/mt10_dev"))
    p.add_argument("--task", default="pick-place")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("docs/img"))
    p.add_argument("--chain", type=int, metavar="I", help="instead: evaluation chain I, by the expert")
    p.add_argument("--strip", type=int, metavar="I", help="instead: chain I's static view at each subtask start")
    args = p.parse_args(argv)
    if args.chain is not None:
        return chain_pictures(args.chain, args.out)
    if args.strip is not None:
        chain_strip(args.strip, args.out / "chains.png")
        return 0

    log = EpisodeLog.from_dataset(DemoDataset(args.data, tasks=[args.task]), args.episode)
    actions = np.stack(log.action)
    for t in range(0, len(log), 10):  # stand-in "predictions": the expert's next 10 actions
        log.chunks[t] = actions[t : t + 10]
        log.predicted_paths[t] = chunk_to_ee_path(log.state[t][:3], actions[t : t + 10])
    log.meta["note"] = "predicted = the expert's next 10 actions (no policy in this picture)"
    print(log)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shoot_rerun(record_rrd(log, tmp / "episode.rrd"), tmp / "rerun.png")
        save_small(tmp / "rerun.png", args.out / "rerun.png", 1100)
        # Slow playback (4 steps/s) so that the shot falls mid-episode.
        html = export_html(log, tmp / "episode.html", fps=4)
        screenshot_html(html, tmp / "viser.png", size=(1000, 700), wait_s=12)
        save_small(tmp / "viser.png", args.out / "viser.png", 900)
    return 0


def shoot_rerun(rrd: Path, png: Path) -> Path:
    """The real rerun web viewer, fed by `rerun --web-viewer FILE.rrd` on local ports."""
    web, grpc = free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    proc = subprocess.Popen(
        [str(rerun), "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc),
         "--hide-welcome-screen", str(rrd)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        time.sleep(3)
        url = f"http://127.0.0.1:{web}?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        return screenshot_url(url, png, size=(1280, 720), wait_s=40, hide_notifications=False)
    finally:
        # The `rerun` script is a Python wrapper around the viewer binary, which it starts as a
        # child: stopping the wrapper alone left the viewer running (and spinning a core).
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def chain_pictures(index: int, out: Path) -> int:
    """Evaluation chain ``index`` by the expert, recorded and screenshot in both viewers."""
    from trivla_min.experiments.chain_eval import ExpertAgent, chain_instructions, run_chain
    from trivla_min.sim.chain_scene import ChainEnv
    from trivla_min.sim.chain_tasks import sample_chains
    from trivla_min.viz.chain import ChainRecorder, chain_episode_log
    from trivla_min.viz.chain import record_rrd as record_chain_rrd

    chain = sample_chains(index + 1, 0, "eval")[index]
    steps = ChainRecorder()
    with ChainEnv(render=True, image_size=64) as env:
        record = run_chain(env, ExpertAgent(), chain, instructions=chain_instructions(chain), on_step=steps)
        steps.finish(env)
    print(f"chain {index}: {record['subtasks']}, completed {record['completed']}, {len(steps.state)} steps")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shoot_rerun(record_chain_rrd(steps, record, tmp / "chain.rrd"), tmp / "rerun.png")
        save_small(tmp / "rerun.png", out / "chain_rerun.png", 1100)
        # 20 steps/s: the shot, 22 s in, falls in the chain's third or fourth subtask
        html = export_html(chain_episode_log(steps, record), tmp / "chain.html", fps=20)
        screenshot_html(html, tmp / "viser.png", size=(1000, 700), wait_s=22)
        save_small(tmp / "viser.png", out / "chain_viser.png", 900)
    return 0


def chain_strip(index: int, out: Path, size: int = 128, width: int = 160) -> Path:
    """Evaluation chain ``index`` by the expert: the static view at the start of each subtask and
    at the end, captioned with the subtask, in one row (``out``, a PNG)."""
    from PIL import ImageDraw

    from trivla_min.experiments.chain_eval import ExpertAgent, chain_instructions, run_chain
    from trivla_min.sim.chain_scene import ChainEnv
    from trivla_min.sim.chain_tasks import sample_chains

    chain = sample_chains(index + 1, 0, "eval")[index]
    frames: list[tuple[str, np.ndarray]] = []

    def on_step(k, t, obs, action, env):
        if t == 0:
            frames.append((f"{k + 1}. {chain['subtasks'][k].replace('-', ' ')}", np.asarray(obs["static"]).copy()))

    with ChainEnv(render=True, image_size=size) as env:
        record = run_chain(env, ExpertAgent(), chain, instructions=chain_instructions(chain), on_step=on_step)
        end = env.render_view(env.config.static_camera)
        frames.append((f"end: {record['completed']}/{len(chain['subtasks'])}", end))
    print(f"chain {index}: {record['subtasks']}, completed {record['completed']}")
    cap = 18
    sheet = Image.new("RGB", (width * len(frames), width + cap), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (text, img) in enumerate(frames):
        sheet.paste(Image.fromarray(img).resize((width, width), Image.LANCZOS), (i * width, cap))
        draw.text((i * width + 3, 3), text, fill="black")
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.quantize(colors=256, method=Image.MEDIANCUT).save(out, optimize=True)
    print(f"{out}: {sheet.size[0]}x{sheet.size[1]}, {out.stat().st_size / 1000:.0f} KB")
    return out


if __name__ == "__main__":
    sys.exit(main())
