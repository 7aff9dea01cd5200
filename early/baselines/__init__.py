"""The paper's baselines, one readable module each, on the shared env, oracle and evaluation.

- :mod:`early.baselines.ddpg_lfd`: DDPG from demonstrations (Vecerik et al. 2017).
- :mod:`early.baselines.i_arld`: active RL from demonstration with per-state queries and
  short oracle takeovers (Chen et al.).
- :mod:`early.baselines.gail`: generative adversarial imitation (Ho & Ermon 2016).
- :mod:`early.baselines.bc`: behaviour cloning.

``sac`` and ``sac-lfd`` are EARLY's own learner without, or with up-front, demos, and the
ablations ``early-bernoulli`` and ``early-current`` are query rules in :mod:`early.query`;
:data:`early.methods.METHODS` lists them all.
"""
