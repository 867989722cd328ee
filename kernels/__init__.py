"""Warp kernels of wbp (installed as ``wbp.kernels``): rendering, unary, pairwise/messages, resampling.

Kernels only: allocation and launches live in the ``wbp`` package.
"""
