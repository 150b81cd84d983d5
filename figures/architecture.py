"""The architecture figure: TriVLA's three systems with every tensor's shape, read from the configs.

    python figures/architecture.py                 # -> figures/out/architecture.{png,md}
    python -m figures                              # draws it with every other figure

Two columns: the configuration trained here (the ``cpu`` policy on the ``fast`` System 2/3 that
ship in checkpoints/, the paper's full system: System 2 + 3 + state, no image CNN) and the
``paper`` presets (Eagle-2's vision side, SVD's sizes, VPP's Video Former, GR00T N1's head with
TriVLA's chunk of 10). Nothing is built or run: each shape comes from the config classes the
models are built from (``tensor_shapes``), and ``tests/test_figures.py`` checks that a forward
pass of the small configuration gives exactly these shapes. Each system takes the views at its
own size; the two paper presets differ (224 px for Eagle-2's SigLIP, 256 px for SVD), so a
paper-sized full system resizes the camera images per system.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyBboxPatch  # noqa: E402

from trivla_min.core.utils import atomic_write_bytes  # noqa: E402
from trivla_min.system1.policy import PolicyConfig  # noqa: E402
from trivla_min.system2.vlm import VLMConfig  # noqa: E402
from trivla_min.system3.video import VideoConfig  # noqa: E402

EXAMPLE = "open the drawer"  # the instruction whose word pieces set Q_vl's length in the figure
COLUMNS = {"trained here (cpu policy, fast System 2/3)": ("cpu", "fast"), "paper presets": ("paper", "paper")}
SYSTEM_COLORS = {"input": "#eeeeee", "System 2": "#d8e8f8", "System 3": "#f8e0d0", "System 1": "#dff0d8"}


def configs(policy_preset: str, systems_preset: str) -> tuple[PolicyConfig, VLMConfig, VideoConfig]:
    """The full system's three configs, the policy sized from System 2/3 as training sizes it."""
    vlm, video = VLMConfig.preset(systems_preset), VideoConfig.preset(systems_preset)
    u = video.unet
    f_p = {"frames": u.frames, "feature_size": u.feature_size, "feature_channels": u.feature_channels}
    policy = PolicyConfig.preset(policy_preset, variant="full", image_size=video.autoencoder.image_size,
                                 vl_dim=vlm.lm_width, video_former=f_p)  # fmt: skip
    return policy, vlm, video


def text_tokens(vlm: VLMConfig, instruction: str = EXAMPLE) -> int:
    """Word pieces of ``instruction`` the VLM keeps (MiniLM's tokenizer, cut at max_text_tokens)."""
    from trivla_min.core.text import load_tokenizer

    return min(len(load_tokenizer().tokenize(instruction)), vlm.max_text_tokens)


def tensor_shapes(policy_preset: str, systems_preset: str, batch: int = 1) -> list[tuple[str, str, tuple, str]]:
    """(system, tensor, shape, how it is made) of one control step of the full system, in order."""
    p, vlm, video = configs(policy_preset, systems_preset)
    b, s, vf, head = batch, video.autoencoder.image_size, p.video_former, p.head
    n_view = vlm.tokens_per_view
    n_vl = 1 + vlm.num_image_tokens + text_tokens(vlm) + 1  # CLS, [marker, tokens] per view, text, SEP
    z = video.autoencoder.latent_size
    u = video.unet
    return [
        ("input", "static, wrist views", (b, 3, s, s),
         "uint8 camera images; the instruction reaches both systems (System 2: word pieces, System 3: MiniLM states)"),
        ("input", "state", (b, 4), "hand xyz + gripper, normalised"),
        ("System 2", "image tokens per view", (b, n_view, vlm.lm_width),
         f"{vlm.image_size} px views, ViT {vlm.vit_layers} x {vlm.vit_width}, patch {vlm.patch_size}, "
         f"pixel shuffle {vlm.shuffle}, projected to the LM's width"),
        ("System 2", "Q_vl", (b, n_vl, vlm.lm_width),
         f"LM layer {vlm.select_layer} of [CLS, views, '{EXAMPLE}', SEP]"),
        ("System 3", "z(s_t)", (b, video.autoencoder.latent_channels, z, z), f"autoencoder latent of each {s} px view"),
        ("System 3", "x_t' (frozen noise)", (b, u.frames, u.latent_channels, z, z),
         f"one UNet pass, T = {u.frames} frames, stride {video.video_stride}"),
        ("System 3", "F_p per view", (b, u.frames, u.feature_channels, u.feature_size, u.feature_size),
         f"up blocks {list(u.feature_blocks)} resized to {u.feature_size} x {u.feature_size}"),
        ("System 1", "Q_p", (b, vf["frames"] * vf["queries"], vf["out_dim"]),
         f"Video Former {vf['layers']} x {vf['width']}: spatial then temporal attention, {vf['queries']} "
         "queries per frame"),
        ("System 1", "Q_vl projected", (b, n_vl, p.width), f"linear {vlm.lm_width} -> {p.width}"),
        ("System 1", "Q_s", (b, 1, p.width), "state encoder (per embodiment)"),
        ("System 1", "conditioning [Q_p ; Q_vl]", (b, vf["frames"] * vf["queries"] + n_vl, p.width),
         "cross-attended by the head"),
        ("System 1", "action chunk", (b, head["chunk"], 4),
         f"DiT {head['blocks']} blocks x {head['width']}, {head['euler_steps']} Euler steps of flow matching"),
    ]  # fmt: skip


def _fmt(shape: tuple) -> str:
    return "(" + ", ".join("B" if i == 0 else str(d) for i, d in enumerate(shape)) + ")"


def markdown() -> str:
    """Both columns' shapes as one Markdown table."""
    cols = {name: tensor_shapes(*presets) for name, presets in COLUMNS.items()}
    names = list(cols)
    lines = [f"| system | tensor | {' | '.join(names)} |", "|---|---|" + "---|" * len(names)]
    for i, (system, tensor, _, _) in enumerate(cols[names[0]]):
        lines.append(f"| {system} | {tensor} | " + " | ".join(f"{_fmt(cols[n][i][2])}" for n in names) + " |")
    return "\n".join(lines) + "\n"


# where each tensor sits in a panel: (first lane, last lane, row); lanes 0-2 are System 2, System 3
# and the state, rows run top (inputs) to bottom (the action chunk)
LAYOUT = {
    "static, wrist views": (0, 1, 0), "state": (2, 2, 0),
    "image tokens per view": (0, 0, 1), "Q_vl": (0, 0, 2), "Q_vl projected": (0, 0, 4),
    "z(s_t)": (1, 1, 1), "x_t' (frozen noise)": (1, 1, 2), "F_p per view": (1, 1, 3), "Q_p": (1, 1, 4),
    "Q_s": (2, 2, 4), "conditioning [Q_p ; Q_vl]": (0, 1, 5), "action chunk": (0, 2, 6),
}  # fmt: skip
ARROWS = [("static, wrist views", "image tokens per view"), ("static, wrist views", "z(s_t)"),
          ("image tokens per view", "Q_vl"), ("Q_vl", "Q_vl projected"),
          ("Q_vl projected", "conditioning [Q_p ; Q_vl]"),
          ("z(s_t)", "x_t' (frozen noise)"), ("x_t' (frozen noise)", "F_p per view"), ("F_p per view", "Q_p"),
          ("Q_p", "conditioning [Q_p ; Q_vl]"), ("state", "Q_s"), ("Q_s", "action chunk"),
          ("conditioning [Q_p ; Q_vl]", "action chunk")]  # fmt: skip
LANE_W, BOX_H = 1 / 3, 0.74


def _box(tensor: str) -> tuple[float, float, float]:
    """(left, right, centre y) of a tensor's box."""
    l0, l1, row = LAYOUT[tensor]
    return l0 * LANE_W + 0.01, (l1 + 1) * LANE_W - 0.01, float(row)


def _column(ax, title: str, rows: list[tuple]) -> None:
    """One preset's diagram: a box per tensor, coloured by system, in three lanes (System 2,
    System 3, state) that meet in the head's conditioning; arrows follow the data."""
    import textwrap

    ax.set_xlim(0, 1)
    ax.set_ylim(-0.5, max(r for _, _, r in LAYOUT.values()) + 0.5)
    ax.invert_yaxis()
    ax.axis("off")
    ax.set_title(title, fontsize=10, pad=22)
    for src, dst in ARROWS:
        (a0, a1, ya), (b0, b1, yb) = _box(src), _box(dst)
        xa = xb = (max(a0, b0) + min(a1, b1)) / 2 if max(a0, b0) < min(a1, b1) else None
        if xa is None:
            xa, xb = (a0 + a1) / 2, (b0 + b1) / 2
        ax.annotate("", (xb, yb - BOX_H / 2), (xa, ya + BOX_H / 2),
                    arrowprops=dict(arrowstyle="->", color="0.45", lw=0.9))  # fmt: skip
    for system, tensor, shape, how in rows:
        x0, x1, y = _box(tensor)
        ax.add_patch(FancyBboxPatch((x0, y - BOX_H / 2), x1 - x0, BOX_H, boxstyle="round,pad=0.005",
                                    fc=SYSTEM_COLORS[system], ec="0.4", lw=0.8))  # fmt: skip
        ax.text(x0 + 0.01, y - 0.2, f"{tensor}  {_fmt(shape)}", fontsize=7.2, va="center", weight="bold")
        width = int(52 * (x1 - x0) / LANE_W)
        ax.text(x0 + 0.01, y + 0.13, textwrap.fill(how, width), fontsize=6.2, va="center", color="0.25",
                linespacing=1.0)  # fmt: skip
    for lane, name in enumerate(("System 2 (VLM)", "System 3 (video model)", "state")):
        ax.text((lane + 0.5) * LANE_W, -0.62, name, ha="center", fontsize=8, color="0.3")


def draw(out: str | Path) -> tuple[Path, Path]:
    """figures/out/architecture.png (the diagrams) and architecture.md (the table)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cols = {name: tensor_shapes(*presets) for name, presets in COLUMNS.items()}
    fig, axes = plt.subplots(1, len(cols), figsize=(8.5 * len(cols), 7.2))
    for ax, (name, rows) in zip(axes, cols.items()):
        _column(ax, name, rows)
    fig.suptitle("TriVLA's full system, one control step (B = batch). Blue: System 2, orange: System 3, "
                 "green: System 1 (Video Former, state encoder, flow-matching DiT head)", fontsize=9)  # fmt: skip
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    png = out / "architecture.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    md = out / "architecture.md"
    atomic_write_bytes(md, markdown().encode())
    return png, md


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python figures/architecture.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    a = p.parse_args(argv)
    for f in draw(a.out):
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
