"""System 3, Episodic Dynamics Perception: a compact SVD-style latent video diffusion model read in ONE step.

video            autoencoder + spatio-temporal UNet; F_p = up-sampling features at t = 1
video_diffusers  the same feature API over diffusers' SVD UNet (the full-size path)
train            trivla-min train-video: autoencoder, then the UNet (x0-prediction)
probes           linear probes: does F_p carry the future?
latency          one-step features against full sampling, timed (train-video, bench system3)
"""
