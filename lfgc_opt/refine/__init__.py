"""Controllers beyond the paper: the sampled plan refined by a CasADi NLP, and the
optimised MPC.

- :mod:`.refiner` - :class:`~.refiner.TrajectoryRefiner` and its
  :class:`~lfgc_opt.config.RefineConfig` (defined in ``config.py`` with the other
  configurations, importable from ``.refiner`` too): the NLP around the sampled plan
  (bicycle (1) `eq:kinematic_bicycle`, cost of (22) `eq:opt_expect_reward`);
- :mod:`.variants` - :class:`~.variants.RefinedLFGC` (sampled step, then the refiner) and
  the comparison helpers (ride metrics, random merges);
- :mod:`.optimised` - :class:`~.optimised.OptimisedLFGC` (the continuous form of (22));
- :mod:`.ocp`, :mod:`.solvers` - the NLP building blocks and solver options.

This package replaced the module ``lfgc_opt.refine`` of the flat layout: its names
(``from lfgc_opt.refine import TrajectoryRefiner``) are forwarded to :mod:`.refiner`,
imported on first use so that importing :mod:`.solvers` alone stays light.
"""

from ..compat import forward as _forward


def __getattr__(name: str):
    return _forward(__name__, f"{__name__}.refiner", name)
