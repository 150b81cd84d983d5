"""System 2, Episodic Multimodal Perception: a small Eagle-2-style VLM whose layer-k states are Q_vl.

vlm     ViT + pixel shuffle + connector + MiniLM cut at layer k
vlm_hf  the full-size path over transformers' Idefics3 / SmolVLM classes
train   trivla-min train-vlm: SigLIP-style pretraining on simulator captions
probes  linear probes of Q_vl per layer; the held-out-paraphrase test
"""
