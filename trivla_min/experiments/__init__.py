"""The paper's measurements: closed-loop evaluation, statistics, Table 4, chains, pretraining, probes.

evaluate      trivla-min eval: the held-out scene protocol, resumable per task
stats         trivla-min compare: bootstrap over scenes and seeds, paired differences
ablation      trivla-min ablation: Table 4 with seeds and intervals
sweep         trivla-min sweep: a second training budget per row, chosen on validation scenes
chain_eval    trivla-min eval-chains: CALVIN's average length on the chain set
pretrain      trivla-min pretrain: System 2 and 3 on the 47-task corpus
probes_prior  trivla-min probes: is the corpus prior real?
oracle        trivla-min oracle: bounds with the true future (O1-O3) or the true scene caption (System 2)
reproduce     trivla-min reproduce: the README's main job
lerobot_policy  a LeRobot policy (ACT, Diffusion) in our evaluator, over a pipe to LeRobot's Python
lerobot_server  its other end, run by LeRobot's own Python (imports nothing from trivla_min)
paper         every number compared against: the paper's tables, baselines, our targets
"""
