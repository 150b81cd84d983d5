"""Data on disk and in memory: demonstrations, captions, episode logs, LeRobot v3.

    dataset         the demonstration format, its validation on load, training windows
    lerobot_format  LeRobotDataset v3.0 both ways (export ours, import theirs)
    captions        captions from simulator state: System 2's pretraining text
    episode_log     one episode as the viewers see it
"""
