"""Synthetic scenes, trajectories and observation models (installed as ``linebackend.datasets``)."""
