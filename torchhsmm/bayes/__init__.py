"""The Bayesian variant of the HSMM: priors in place of eq. (19)'s Tikhonov term.

* :mod:`torchhsmm.bayes.prior`: conjugate priors and MAP-EM (``HSMM.fit(demos, prior=...)``),
  torch only.
"""

from .prior import NIW, HSMMPrior, inverse_wishart_log_prob, model_blocks, prior_from_sigmas, tikhonov_prior, weak_prior

__all__ = ["NIW", "HSMMPrior", "model_blocks", "weak_prior", "prior_from_sigmas", "tikhonov_prior",
           "inverse_wishart_log_prob"]
