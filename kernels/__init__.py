"""Warp kernels of wbp (installed as ``wbp.kernels``): rendering, unary, pairwise/messages, resampling,
augmentation, object flips and ICP (``common``: what they share).

Kernels only: allocation and launches live in the ``wbp`` package.
"""
