"""The paper's experiments (Sec. 3), as batched pure functions over rollouts.

Importing the package registers every servoing experiment's builder (registry.py), one module
each, in the order of `BUILDER_MODULES`: the order `registry.EXPERIMENTS` and
`servo.EXPERIMENTS` list them in. A new experiment's module goes at the end of that tuple.
"""

import importlib

# Each registers its experiment.
BUILDER_MODULES = ("ball", "bullseye", "straw", "hand", "free", "moving", "moving_hand", "drifting_head")

for _module in BUILDER_MODULES:
    importlib.import_module(f"{__name__}.{_module}")
