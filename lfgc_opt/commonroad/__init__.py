"""CommonRoad as a home for the LFGC (optional extras, issue #11).

Three paths share one conversion from a lanelet network to the controller's road
(:func:`lfgc_opt.data.commonroad.read_commonroad`: lane ids, the straightened
:class:`~lfgc_opt.data.commonroad.RoadFrame`, the :class:`~lfgc_opt.data.tracks.ReplayRoad`)
and one selection of interacting vehicles (:func:`lfgc_opt.data.replay.select_interacting`):

- :mod:`.problems`: the planning problems of a CommonRoad file -> closed-loop runs through
  :func:`lfgc_opt.experiments.replay_experiment.run_replay`, judged by commonroad-io's own
  goal check;
- :mod:`.solution`: the executed trajectory -> a CommonRoad solution file (KS model) and the
  drivability checker's feasibility, collision and road-compliance checks;
- :mod:`.sumo`: interactive scenarios with SUMO simulating the other vehicles reactively.

Nothing here is imported by the core; ``commonroad-io`` / ``commonroad-drivability-checker``
/ ``commonroad-sumo`` are imported inside the functions that need them.
"""
