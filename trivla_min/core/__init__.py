"""What every system shares: the image convention, the timestep embedding, the augmentation,
files written atomically and read with validation, checkpoints, result records."""
