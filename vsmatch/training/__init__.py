"""Training: the train loop, datasets (real pairs with ground truth, synthetic scenes, official
HDF5 dumps), their caches, augmentation and the losses.

Nothing in the inference core or the applications imports this package; only the commands
that train (``vsmatch train``, ``vsmatch dataset``, ``vsmatch adapt``) do (tests/test_layout.py).
"""
