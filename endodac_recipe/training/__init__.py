"""Training a run: the networks, their optimisers, the loop, its checkpoints and its folder.

- :mod:`~endodac_recipe.training.system`: the networks of one run (DepthNet, Pose-Intrinsics, lighting) and one step;
- :mod:`~endodac_recipe.training.optimisers`: the two AdamW and their parameter groups;
- :mod:`~endodac_recipe.training.data`: the run's training data, its order and its evaluation data;
- :mod:`~endodac_recipe.training.trainer`: the loop (:func:`~endodac_recipe.training.trainer.train`);
- :mod:`~endodac_recipe.training.checkpoint`: atomic checkpoints and resuming;
- :mod:`~endodac_recipe.training.run_folder`: a run's folder (:class:`~endodac_recipe.training.run_folder.RunFolder`);
- :mod:`~endodac_recipe.training.pipeline`: train, then evaluate and export (what ``endodac train`` runs).

Nothing is imported here, so that importing one module does not import torch through the others.
"""
