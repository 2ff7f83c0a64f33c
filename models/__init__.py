"""Pyro model files of the grasping Bayesian network (Fig. 2) and the priors they use."""

from models.sphere import UniformSphere, VonMisesFisher

__all__ = ["UniformSphere", "VonMisesFisher"]
