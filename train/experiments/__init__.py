"""Experiments on top of the training core: the ablation table, the main job's schedule check,
data-parallel scaling and the training-step benchmark. Nothing in the core imports from here."""
