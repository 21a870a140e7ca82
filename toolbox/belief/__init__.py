"""Belief filters: hidden-type hypotheses with the Bayesian update f_L and the inferred bound Û(z), and
continuous Gaussian filters (KF, EKF, UKF) with the Cholesky-factored information state."""

from toolbox.belief.gaussian import ContinuousFilter, gaussian_state_dim, pack_gaussian, unpack_gaussian
from toolbox.belief.hypotheses import CANDIDATES_PER_TYPE, BoxTypeHypotheses
from toolbox.belief.kalman import ExtendedKalmanFilter, KalmanFilter
from toolbox.belief.unscented import MerweSigmaPoints, UnscentedKalmanFilter

__all__ = ["BoxTypeHypotheses", "CANDIDATES_PER_TYPE", "ContinuousFilter", "KalmanFilter", "ExtendedKalmanFilter",
           "UnscentedKalmanFilter", "MerweSigmaPoints", "pack_gaussian", "unpack_gaussian", "gaussian_state_dim"]
