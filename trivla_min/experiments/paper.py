"""Every number this repository compares against, in one place: the paper's tables, the
published baselines, and the project's own targets (marked as ours).

Sources: TriVLA (ICLR 2026), Table 3 (MetaWorld, 50 tasks by difficulty) and Table 4 (CALVIN
ABC->D sub-system ablation, one H100); VPP's published multi-task MetaWorld numbers as the issue
tracker quotes them (50 demonstrations per task). Nothing here is measured by this repository.
"""

from __future__ import annotations

# Table 4: average length of 5-instruction chains on CALVIN, chunk latency, parameters
TABLE4 = {
    "policy_only": {"avg_len": 3.68, "latency_ms": 29.29, "params": "0.53B"},
    "s3": {"avg_len": 4.06, "latency_ms": 115.19, "params": "1.87B"},
    "s2s3": {"avg_len": 4.37, "latency_ms": 142.69, "params": "3.39B"},
}
# latency of the whole system over the policy alone: 142.69 / 29.29 = 4.9
TABLE4_OVERHEAD = TABLE4["s2s3"]["latency_ms"] / TABLE4["policy_only"]["latency_ms"]

# Table 3: MetaWorld success by difficulty group (28 easy, 11 middle, 11 hard tasks)
TABLE3 = {
    "RT-1": {"easy": 0.603, "middle": 0.030, "hard": 0.014, "mean": 0.331},
    "Diffusion Policy": {"easy": 0.433, "middle": 0.072, "hard": 0.089, "mean": 0.299},
    "Susie": {"easy": 0.542, "middle": 0.213, "hard": 0.244, "mean": 0.420},
    "GR-1": {"easy": 0.695, "middle": 0.337, "hard": 0.448, "mean": 0.582},
    "VPP": {"easy": 0.822, "middle": 0.507, "hard": 0.519, "mean": 0.679},
    "TriVLA": {"easy": 0.857, "middle": 0.528, "hard": 0.563, "mean": 0.714},
}
# the printed mean; the groups weighted by their task counts give 0.720 (SPEC's note)
METAWORLD_MEAN = TABLE3["TriVLA"]["mean"]
# VPP's published multi-task MetaWorld numbers (50 demonstrations per task)
VPP_MULTITASK = {"easy": 0.818, "middle": 0.493, "hard": 0.526}

# Ours, not the paper's
CHUNK_TARGET_MS = 28.0  # the full system's chunk p50 on one thread (python -m trivla_min.bench policy)
MT10_SUCCESS_GOAL = 0.80  # the full system's mean success on MT10 held-out scenes
