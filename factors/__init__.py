"""GTSAM factors for line landmarks (installed as ``linebackend.factors``)."""
