"""What every system shares.

images       the image convention (uint8 <-> [-1, 1]) and DrQ's random shift
embeddings   the sinusoidal timestep embedding (action head and video model)
attention    multi-head attention, the one block of the head, the Video Former and System 3
text         MiniLM, the pretrained language model that ships in a wheel
config       one way to configure: dataclasses with presets (Cls.preset), --set KEY=VALUE, checks
training     the one training loop of the three trainers: schedule, resume, EMA, config check
utils        atomic files, validated reads, seeds, locks, metrics logs, worker pools
checkpoints  one checkpoint written and read back checked; the shipped checkpoints/ and their manifest
outputs      what --record and --out may overwrite (only what the command made), checked before the work
distributed  devices, number formats, data-parallel training
tracing      traced inference: fixed-shape work as frozen TorchScript graphs, checked on first use
record       result records under results/ (the docs' numbers)
machine      what a measurement ran on (CPU, threads, torch)
percent      percent-format (# %%) scripts read without a notebook package
"""
