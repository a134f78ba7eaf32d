"""The experiment drivers: they may import every other part of the package, nothing
imports them (except the registry's ablation controllers, on demand).

- :mod:`.paper` - the paper's experiments: leader/follower cases (Sec. V-A) and IDM cases
  (Sec. V-B);
- :mod:`.campaign_episode` - one generated merge of a campaign (:mod:`lfgc_opt.campaign`);
- :mod:`.replay_scenarios`, :mod:`.replay_experiment`, :mod:`.replay_plots` - recorded
  US-101 merges replayed with the ego (Sec. V-C);
- :mod:`.baselines` - the ablation controllers the campaigns compare against.

This package replaced the module ``lfgc_opt.experiments`` of the flat layout: its names
(``from lfgc_opt.experiments import run_lf_experiment``) are forwarded to :mod:`.paper`,
imported on first use.
"""

from ..compat import forward as _forward


def __getattr__(name: str):
    return _forward(__name__, f"{__name__}.paper", name)
