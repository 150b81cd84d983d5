"""The architecture figure's shapes are the code's: a forward pass of the configuration trained
here gives every shape ``figures.architecture.tensor_shapes`` reads from the configs."""

from __future__ import annotations

import numpy as np
import torch

from figures.architecture import configs, draw, markdown, tensor_shapes
from trivla_min.core.utils import torch_threads
from trivla_min.data.dataset import Normalizer
from trivla_min.system1.policy import TriVLAPolicy, video_features
from trivla_min.system2.vlm import VLM
from trivla_min.system3.video import VideoModel


def test_architecture_shapes_match_a_forward_pass(tmp_path):
    torch.manual_seed(0)
    with torch_threads(1):
        p, vcfg, mcfg = configs("cpu", "fast")
        vlm, video = VLM(vcfg).eval(), VideoModel(mcfg).eval()
        policy = TriVLAPolicy(p).eval().attach_sources(video=video, vlm=vlm)
        unit = Normalizer(np.full(4, -1.0, np.float32), np.ones(4, np.float32))
        policy.set_normalizers(unit, unit)
        img = torch.zeros(1, 3, 64, 64, dtype=torch.uint8)
        text = ["open the drawer"]
        with torch.no_grad():
            fs, fw = video_features(video, img, img, text)
            q_s, cond, _ = policy.encode({"static": img, "wrist": img, "state": torch.zeros(1, 4), "instruction": text})
            got = {
                "static, wrist views": tuple(img.shape),
                "state": (1, 4),
                "image tokens per view": tuple(vlm.encode_images(img, img)[:, 0].shape),
                "Q_vl": tuple(vlm(img, img, text)[0].shape),
                "z(s_t)": tuple(video.autoencoder.encode(img).shape),
                "x_t' (frozen noise)": (1, *video.feature_noise.shape),
                "F_p per view": tuple(fs.shape),
                "Q_p": tuple(policy.video_former(fs, fw).shape),
                "Q_vl projected": tuple(policy.vl_proj(vlm(img, img, text)[0]).shape),
                "Q_s": tuple(q_s.shape),
                "conditioning [Q_p ; Q_vl]": tuple(cond.shape),
            }
            chunk = policy.predict_action_chunk(
                {"static": np.zeros((64, 64, 3), np.uint8), "wrist": np.zeros((64, 64, 3), np.uint8),
                 "state": np.zeros(4, np.float32)}, text[0])  # fmt: skip
        got["action chunk"] = (1, *chunk.shape)
    want = {tensor: shape for _, tensor, shape, _ in tensor_shapes("cpu", "fast")}
    assert got == want
    # the paper column resolves from the configs alone (nothing of 1B parameters is built)
    paper = {tensor: shape for _, tensor, shape, _ in tensor_shapes("paper", "paper")}
    assert paper["action chunk"] == (1, 10, 4) and paper["Q_p"] == (1, 16 * 14, 1536)
    png, md = draw(tmp_path)
    assert png.stat().st_size > 10_000 and md.read_text() == markdown()
