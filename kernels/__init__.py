"""Warp kernels of nonprehensile, one file per concern; installed as ``nonprehensile.kernels``."""
