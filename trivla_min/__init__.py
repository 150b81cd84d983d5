"""trivla-min: TriVLA's three systems, small enough to train and evaluate on a laptop CPU.

Modules, in the order the chapters teach them:
    tasks, language   task names, suites, instructions and paraphrases
    env               MetaWorld with two camera views and proprioceptive state only
    dataset           the demonstration format and training windows
    bench             benchmark scripts (python -m trivla_min.bench NAME)

Importing the package is cheap: submodules load torch or mujoco only when imported.
"""

__version__ = "0.1.0"
