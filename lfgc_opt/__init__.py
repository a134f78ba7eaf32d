"""lfgc-opt: the Leader-Follower Game Controller for autonomous forced merges.

Liu, Li, Tseng, Kolmanovsky, Girard, "Interaction-Aware Trajectory Prediction and Planning
for Autonomous Vehicles in Forced Merge Scenarios", IEEE T-ITS 2023.

The layout follows the algorithm: dynamics -> trajectories -> reward -> game -> policies
-> estimator -> controller (sampled) -> refine (CasADi), with the simulator, scenarios and
data loaders beside it (docs/design.md "Package layout"). ``__all__`` is the public API:
the core plus the controllers beyond the paper (``RefinedLFGC``, ``RefineConfig``,
``TrajectoryRefiner``, ``OptimisedLFGC``), the learned predictor (``LearnedPolicy``) and the
steppable simulation (``World``); docs/api.md lists every name
(``tests/test_public_api.py``). A minimal use::

    import lfgc_opt as lf

    scenario = lf.leader_follower_scenario("b")
    controller = lf.SampledLFGC(lf.LFGCConfig(), scenario.road)
    result = lf.run_episode(scenario, controller)
    print(result.outcome, result.merge_slot)
"""

from . import compat  # noqa: F401 - installs the aliases of the old module paths
from .config import (
    ControllerConfig,
    EstimatorConfig,
    LFGCConfig,
    LibraryConfig,
    RefineConfig,
    RewardConfig,
    VehicleGeometry,
)
from .controller import Diagnostics, Observation, Plan, SampledLFGC
from .dynamics import BicycleParams, bicycle_rhs, euler_step, longitudinal_step
from .estimator import RoleEstimator
from .game import ROLES, solve_pair_games
from .learning.learned import LearnedPolicy
from .policies import ExactGamePolicy, Policy
from .refine.optimised import OptimisedConfig, OptimisedLFGC
from .refine.refiner import TrajectoryRefiner
from .refine.variants import RefinedLFGC
from .registry import CONTROLLER_NAMES, POLICY_NAMES, make_controller, make_policy
from .road import MergeRoad
from .sim.scenarios import LF_CASES, leader_follower_scenario
from .sim.simulator import EpisodeResult, Scenario, VehicleSpec, World, run_episode
from .trajectories import build_ego_library, build_highway_library, initial_ego_state
from .validation import LFGCInputError

__version__ = "0.1.0"

__all__ = [
    "BicycleParams",
    "CONTROLLER_NAMES",
    "ControllerConfig",
    "Diagnostics",
    "EpisodeResult",
    "EstimatorConfig",
    "ExactGamePolicy",
    "LFGCConfig",
    "LFGCInputError",
    "LF_CASES",
    "LearnedPolicy",
    "LibraryConfig",
    "MergeRoad",
    "Observation",
    "OptimisedConfig",
    "OptimisedLFGC",
    "POLICY_NAMES",
    "Plan",
    "Policy",
    "ROLES",
    "RefineConfig",
    "RefinedLFGC",
    "RewardConfig",
    "RoleEstimator",
    "SampledLFGC",
    "Scenario",
    "TrajectoryRefiner",
    "VehicleGeometry",
    "VehicleSpec",
    "World",
    "bicycle_rhs",
    "build_ego_library",
    "build_highway_library",
    "euler_step",
    "initial_ego_state",
    "leader_follower_scenario",
    "longitudinal_step",
    "make_controller",
    "make_policy",
    "run_episode",
    "solve_pair_games",
]
