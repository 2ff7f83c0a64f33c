"""The learned parts: the tri-plane occupancy network and the ratio estimators."""

from sbi_grasp.nets.checkpoint import load_checkpoint, save_checkpoint
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig, Planes
from sbi_grasp.nets.ratio import RatioConfig, RatioEnsemble, RatioEnsembleConfig, RatioEstimator

__all__ = ["ConvOccupancyNet", "ConvONetConfig", "Planes", "RatioEstimator", "RatioEnsemble",
           "RatioConfig", "RatioEnsembleConfig", "save_checkpoint", "load_checkpoint"]
