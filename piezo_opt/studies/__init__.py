"""Workflows over the library: the paper's studies, robustness and hyper-parameter sweeps."""
