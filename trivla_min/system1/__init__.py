"""System 1, the policy: state, Q_vl and Q_p in, a 10-step action chunk out, by flow matching.

flow           the flow-matching time convention, noising, Euler integration
action_head    the diffusion transformer (DiT) that cross-attends to the conditions
video_former   F_p -> Q_p: spatial then temporal attention (VPP's Video Former)
state_encoder  robot state -> Q_s, one encoder per embodiment
policy         TriVLAPolicy: the variants (policy_only, s3, s2s3, full) and the public API
standins       random stand-ins for System 2 / 3 with their call signatures (tests, latency budgets)
sources        frozen System 2 / 3 from a run of ours or a Hugging Face directory
checkpoint     a trained policy from its run directory, with its System 2 / 3 re-attached
checkpoint_meta  a policy checkpoint's config, normalisation and sources validated on every load
deploy         DeployedPolicy: the policy as eval and bench run it, traced inference (and timing)
latency        the chunk latency of a policy, part by part (bench policy, ablation)
train          trivla-min train-policy: condition cache, training, train-or-load
"""

from trivla_min.system1 import checkpoint_meta  # noqa: E402, F401  (registers the policy checkpoints' validator)
