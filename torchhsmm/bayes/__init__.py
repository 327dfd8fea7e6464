"""The Bayesian variant of the HSMM: priors in place of eq. (19)'s Tikhonov term.

* :mod:`torchhsmm.bayes.prior`: conjugate priors and MAP-EM (``HSMM.fit(demos, prior=...)``),
  torch only; :mod:`torchhsmm.bayes.squarem`: the SQUAREM extrapolation MAP-EM uses by default.
* :mod:`torchhsmm.bayes.pyro_model`: ``HSMMDistribution`` (a Pyro distribution whose log_prob is
  the differentiable marginal likelihood) and ``BayesianHSMM`` (priors as Pyro sites, SVI from
  the MAP-EM fit, NUTS for small models, relabelled posterior samples).
"""

from .prior import NIW, HSMMPrior, inverse_wishart_log_prob, model_blocks, prior_from_sigmas, tikhonov_prior, weak_prior
from .pyro_model import (LATENT, BayesianHSMM, HSMMDistribution, as_models, posterior_predictive,
                         posterior_state_marginals, relabel)

__all__ = ["HSMMDistribution", "BayesianHSMM", "relabel", "LATENT", "as_models", "posterior_state_marginals",
           "posterior_predictive",
           "NIW", "HSMMPrior", "model_blocks", "weak_prior", "prior_from_sigmas", "tikhonov_prior",
           "inverse_wishart_log_prob"]
