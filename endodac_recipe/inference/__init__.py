"""Inference: frames in, depth files out.

- :mod:`~endodac_recipe.inference.predict`: an image, a frame folder or a video through a trained model;
- :mod:`~endodac_recipe.inference.depth_files`: the files it writes (16-bit PNG, NPY, previews, PLY, video).

A trained model to run comes from :mod:`endodac_recipe.artifacts` (PyTorch or ONNX).
"""
