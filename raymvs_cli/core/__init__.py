"""The bottom layer: types, errors, geometry, settings and process plumbing every stage uses.

Nothing here imports another raymvs package. ``types`` (View, Scene) and ``sparse``
(SparsePoints) are the data the stages hand on; ``geometry`` the projections; ``settings`` the
dataclass mixin every configuration derives from; ``console``, ``progress``, ``runlog``,
``signals``, ``threads``, ``memory`` and ``runtime`` the process around them.
"""
