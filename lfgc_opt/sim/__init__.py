"""The closed-loop simulation (paper Sec. V): scenarios, the world and its drivers'
outcomes, the random-merge generator and the figures.

- :mod:`.scenario_spec` - :class:`~.scenario_spec.Scenario`, :class:`~.scenario_spec.VehicleSpec`;
- :mod:`.simulator` - :class:`~.simulator.World` (``step()``) and ``run_episode``;
- :mod:`.outcome` - success / fail_to_merge / collision and the episode's measures;
- :mod:`.scenarios`, :mod:`.idm_scenarios` - the paper's cases (Sec. V-A, V-B);
- :mod:`.generator` - seeded random merges for campaigns;
- :mod:`.plotting` - the figures (no backend chosen at import).

The simulated drivers (:mod:`lfgc_opt.drivers`, IDM (27)-(29)) stay in the core: the
controller's car-following guard uses the same IDM.
"""
