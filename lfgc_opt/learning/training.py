"""DAgger (Ross et al. 2011) for the leader/follower policy networks (Sec. III-B).

The expert is the exact game (:func:`lfgc_opt.game.solve_pair_games`), the learner the
MLPs of :mod:`lfgc_opt.learning.learned`. One network per role, trained as an 81-way classifier on
the expert's tie-broken choice (cross-entropy).

- Iteration 0 samples pair states from the forced-merge scenario family
  (:func:`sample_scenario_states`): the ego at a random distance from the end of the
  acceleration lane and a random speed, in a random lateral phase (lane keeping, in the
  middle of a lane change with a random elapsed time, nudging, aborting, merged: taken
  from points along random trajectories of the ego library itself), and an interacting
  vehicle in the target lane at an offset dx in [-60, 40] m with a speed in the limits.
- Iterations 1.. roll the *current learner* out: simulated forced merges with random
  leader/follower (and a few IDM / constant-speed) drivers, the ego driven by
  :class:`~lfgc_opt.controller.SampledLFGC` whose closed-loop prediction uses the learner
  (:func:`collect_rollout_states`). Every pair state the learner is asked about is
  recorded (per call: all distinct rows up to a cap, so the current states, the one-,
  two- and three-step-ahead predictions are all represented), labelled by the expert and
  added to the aggregate data set; the networks are then retrained (warm start) on the
  aggregate.
- Finally, held-out states from the final learner's own distribution (one more rollout
  round, never trained on) measure top-1 agreement, agreement up to ties, reward regret
  and the error of the first control.

Everything is seeded (numpy ``Generator`` + ``torch.manual_seed``, one torch thread), so a
run is reproducible on the same machine and library versions. ``python -m
lfgc_opt.learning.training --help`` shows the CLI (the package CLI exposes it as
``lfgc-opt train-policies``).

Layout: the states and labels are :mod:`lfgc_opt.learning.training_data`, the model card
:mod:`lfgc_opt.learning.model_card` (their names are re-exported here). This module (~590 lines)
keeps the fitting, the DAgger loop and its CLI together: :func:`train_policies` alone is
~230 lines of one sequential procedure (iterations, aggregation, held-out evaluation,
saving) that reads best in one piece.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..config import LFGCConfig
from ..game import ROLES
from ..road import MergeRoad
from ..sim.generator import (  # noqa: F401 - the old name of DAgger's random merge
    dagger_scenario as random_scenario,
)
from ..trajectories import highway_profiles
from ..validation import (
    ArgumentParser,
    CLIError,
    nonnegative_int,
    positive_float,
    positive_int,
    run_cli,
    writable_dir,
    writable_file,
)
from .learned import (
    FEATURE_VERSION,
    MODEL_FILES,
    REGIONS,  # noqa: F401 - re-exported
    LearnedPolicy,
    build_network,
    config_fingerprint,
    domain_of,
    fingerprint_digest,
    fold_normalisation,
    n_features,
    package_model_dir,
    region_of,  # noqa: F401 - re-exported
    save_model,
)
from .model_card import model_card_markdown
from .training_data import (  # noqa: F401 - re-exported (this module's old names)
    LANE_WIDTH_RANGE,
    LANE_WIDTH_STEP,
    NOMINAL_SHARE,
    REGION_MIN_AGREEMENT,
    TIE_TOL,
    WIDTH_BINS,
    Labels,
    RecordingPolicy,
    agreement_metrics,
    collect_rollout_states,
    exact_expert,
    grouped_domain_values,
    grouped_features,
    label_grouped,
    label_states,
    per_region_metrics,
    road_with,
    sample_domain_states,
    sample_k_lateral,
    sample_lane_widths,
    sample_scenario_states,
    sha256_of,
    solve_both_roles,
)


# ---------------------------------------------------------------------------- training
def _set_torch_threads():
    import torch

    torch.set_num_threads(1)
    return torch


def fit_network(features, targets, *, hidden, epochs: int, seed: int, init_state=None,
                lr: float = 3e-3, batch_size: int = 512, weight_decay: float = 1e-5,
                feature_mean=None, feature_std=None, progress: bool = False,
                desc: str = "training") -> dict:
    """Train one MLP (cross-entropy over the 81 trajectories); returns the weights.

    Adam with a cosine learning-rate decay; features are standardised with
    ``feature_mean``/``feature_std`` (computed from ``features`` if not given).
    """
    torch = _set_torch_threads()
    g = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    X = np.asarray(features, np.float32)
    if feature_mean is None:
        feature_mean = X.mean(axis=0)
        feature_std = X.std(axis=0)
    feature_std = np.where(np.asarray(feature_std) < 1e-3, 1.0, feature_std).astype(np.float32)
    feature_mean = np.asarray(feature_mean, np.float32)
    Xt = torch.from_numpy((X - feature_mean) / feature_std)
    yt = torch.from_numpy(np.asarray(targets, np.int64))
    net = build_network(X.shape[1], hidden)
    if init_state is not None:
        net.load_state_dict(init_state)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    n = len(Xt)
    steps_per_epoch = max(1, (n + batch_size - 1) // batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs *
                                                steps_per_epoch, pct_start=0.1)
    loss_fn = torch.nn.CrossEntropyLoss()
    net.train()
    last = float("nan")
    for _ in tqdm(range(epochs), desc=desc, unit="epoch", leave=False, disable=not progress):
        perm = torch.randperm(n, generator=g)
        tot = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(Xt[idx]), yt[idx])
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(idx)
        last = tot / n
    net.eval()
    with torch.no_grad():
        train_acc = float((net(Xt).argmax(1) == yt).float().mean())
    return {"state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
            "feature_mean": feature_mean, "feature_std": feature_std, "loss": last,
            "train_top1": train_acc, "hidden": list(hidden)}


def _payload(fit: dict, cfg, road, role, domain=None) -> dict:
    """An in-memory model payload (what :func:`lfgc_opt.learning.learned.read_model` returns); the
    feature version follows from the input size (39: version 1, 40: version 2)."""
    sd = fit["state_dict"]
    n_lin = len(fit["hidden"]) + 1
    w = [sd[f"{2 * i}.weight"].numpy().T.astype(np.float64) for i in range(n_lin)]
    b = [sd[f"{2 * i}.bias"].numpy().astype(np.float64) for i in range(n_lin)]
    w, b = fold_normalisation(w, b, fit["feature_mean"], fit["feature_std"])
    version = 1 if w[0].shape[0] == n_features(cfg, 1) else 2
    return {"role": role, "_weights": w, "_biases": b, "_path": None,
            "fingerprint": config_fingerprint(cfg, road), "hidden": fit["hidden"],
            "feature_version": version, "domain": domain}


def policy_from_fits(fits: dict, cfg: LFGCConfig, road: MergeRoad, ood: str = "network",
                     domain: dict | None = None) -> LearnedPolicy:
    """A :class:`LearnedPolicy` from in-memory training results ``{0: fit, 1: fit}``.

    ``ood="network"`` (default): every row by the network (the learner as trained, for
    DAgger rollouts and evaluation); ``"exact"`` with ``domain`` for the deployed policy.
    """
    return LearnedPolicy(cfg, road, {ROLES[r]: _payload(fits[r], cfg, road, ROLES[r], domain)
                                     for r in (0, 1)}, ood=ood)


# ------------------------------------------------------------------------------ DAgger
def default_model_dir() -> Path:
    """Where the shipped models live (the ``lfgc_opt.models`` package folder)."""
    return Path(str(package_model_dir()))


DEFAULT_HIDDEN = (96, 96, 96, 96, 96)


def train_policies(out_dir=None, *, iterations: int = 5, samples_per_iteration: int = 90000,
                   epochs: int = 6, seed: int = 0, cfg: LFGCConfig | None = None,
                   road: MergeRoad | None = None, eval_samples: int | None = None,
                   hidden=DEFAULT_HIDDEN, final_epochs: int | None = None, cap: int = 24,
                   progress: bool = True, write: bool = True, save_data=None,
                   lr: float = 3e-3, batch_size: int = 1024, expert=None,
                   lane_width_range=LANE_WIDTH_RANGE, augment: float = 0.4,
                   straddle: float = 0.15, checkpoints: bool = False) -> dict:
    """Train both policy networks with DAgger and write them to ``out_dir``.

    ``iterations``: DAgger rounds (round 0 = scenario-family samples, rounds 1.. = the
    learner's own rollouts, half of the states from the leader network's queries, half
    from the follower's); ``samples_per_iteration``: new states per round, each labelled
    by the expert for both roles; ``epochs``: training epochs over the aggregate per round,
    warm-started from the previous round (``final_epochs`` for the last round, default
    ``4 * epochs``); ``eval_samples``: held-out states per role from the final learner's
    distribution (default ``samples_per_iteration // 3``).

    Training domain (feature version 2, lane-normalised): lane widths in
    ``lane_width_range`` (``None``: only the road's width; the fingerprint then records that
    width), the interacting vehicle anywhere from the acceleration lane to beyond the target
    lane (:func:`sample_k_lateral`; in the rollouts ``augment`` of the recorded states are
    moved laterally and ``straddle`` of the simulated vehicles drive off the lane centre),
    speeds 0-35 m/s. The recorded domain (:func:`lfgc_opt.learning.learned.domain_of` over every
    training state) is written into the model files and the card; held-out agreement is
    reported per lateral region and lane-width bin. ``checkpoints``: also write each
    round's networks to ``out_dir/checkpoints/iter<k>/`` (a safety net for long runs).

    Writes ``leader.pt``, ``follower.pt``, ``MODEL_CARD.md`` and ``model_card.json`` (unless
    ``write=False``) and returns the metrics (the content of ``model_card.json``).
    ``expert``: ``expert(states, roles) -> {role: (choice, q)}`` (default
    :func:`exact_expert`; the tests plug in synthetic experts with known answers).
    ``save_data``: optional ``.npz`` path for the aggregated data set (pair states and
    expert choices per role, the iteration of each state) and the held-out states.
    """
    from ..sim.scenarios import LF_ROAD

    t_start = time.perf_counter()
    cfg = cfg or LFGCConfig()
    road = road or LF_ROAD
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    eval_samples = eval_samples or max(1, samples_per_iteration // 3)
    final_epochs = final_epochs or 4 * epochs
    out_dir = Path(out_dir) if out_dir is not None else default_model_dir()
    torch = _set_torch_threads()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    profiles = highway_profiles(cfg.library)
    version = FEATURE_VERSION
    half_width = 0.5 * cfg.geometry.width
    fp = config_fingerprint(cfg, road, lane_width_range=lane_width_range)

    data = {r: {"X": [], "y": []} for r in (0, 1)}
    raw: dict = {"states": [], "widths": [], "iteration": [], "y0": [], "y1": []}
    dom_vals, dom_widths = [], []
    history, fits, policy_for = [], {0: None, 1: None}, None
    label_seconds, n_labelled = 0.0, 0
    outer = tqdm(range(iterations), desc="DAgger", unit="iter", disable=not progress)
    for it in outer:
        t_it = time.perf_counter()
        rec: dict = {"iteration": it}
        if it == 0:
            states, widths = sample_domain_states(samples_per_iteration, rng, cfg, road,
                                                  lane_width_range)
            rec["source"] = "scenario family"
        else:
            # Half of the new states from the leader network's queries, half from the
            # follower's; every state is labelled for both roles (one reward evaluation).
            per_role, per_role_w, info = collect_rollout_states(
                policy_for, (samples_per_iteration + 1) // 2, rng, cfg, road, cap=cap,
                progress=progress, lane_width_range=lane_width_range, augment=augment,
                straddle=straddle)
            states = np.concatenate([per_role[0], per_role[1]])
            widths = np.concatenate([per_role_w[0], per_role_w[1]])
            rec["source"] = "learner rollouts"
            rec["rollouts"] = info
        t_roll = time.perf_counter() - t_it
        labs = label_grouped(states, widths, (0, 1), cfg, road, keep_q=it > 0,
                             progress=progress, expert=expert, desc="  expert labels")
        label_seconds += 2 * labs[0].seconds
        n_labelled += len(states)
        dom_vals.append(grouped_domain_values(states, widths, road))
        dom_widths.append(widths)
        if save_data is not None:
            raw["states"].append(states)
            raw["widths"].append(widths)
            raw["iteration"].append(np.full(len(states), it))
            raw["y0"].append(labs[0].choice)
            raw["y1"].append(labs[1].choice)
        feats = grouped_features(states, widths, cfg, road, version)
        for r in (0, 1):
            lab = labs[r]
            if policy_for is not None:  # the learner that produced the states, before retraining
                own = per_role[r]
                sl = slice(0, len(own)) if r == 0 else slice(len(states) - len(own), None)
                sub = Labels(own, lab.choice[sl], lab.q[sl], 0.0)
                rec[f"{ROLES[r]}_pre_train"] = agreement_metrics(
                    _choose_grouped(policy_for, own, per_role_w[r], r, road), sub, profiles)
            data[r]["X"].append(feats)
            data[r]["y"].append(lab.choice)
            rec[f"{ROLES[r]}_new_samples"] = int(len(lab.choice))
        del labs, feats
        last = it == iterations - 1
        for r in (0, 1):
            X = np.concatenate(data[r]["X"])
            y = np.concatenate(data[r]["y"])
            prev = fits[r]
            fits[r] = fit_network(
                X, y, hidden=hidden, epochs=final_epochs if last else epochs,
                seed=seed + 1000 * it + r,
                init_state=None if prev is None else prev["state_dict"],
                feature_mean=None if prev is None else prev["feature_mean"],
                feature_std=None if prev is None else prev["feature_std"],
                progress=progress, desc=f"  training {ROLES[r]}", lr=lr,
                batch_size=batch_size)
            rec[f"{ROLES[r]}_aggregate_samples"] = int(len(y))
            rec[f"{ROLES[r]}_train_top1"] = fits[r]["train_top1"]
            rec[f"{ROLES[r]}_train_loss"] = fits[r]["loss"]
            del X, y
        policy_for = _LearnerOnRoads(fits, cfg)

        rec["rollout_seconds"] = t_roll
        rec["seconds"] = time.perf_counter() - t_it
        history.append(rec)
        if write and checkpoints and not last:
            domain = domain_of(np.concatenate(dom_vals), np.concatenate(dom_widths))
            _save_models(out_dir / "checkpoints" / f"iter{it}", fits, hidden, fp, version,
                         domain, {"seed": seed, "iteration": it, "complete": False})
        outer.set_postfix(leader=f"{fits[0]['train_top1']:.3f}",
                          follower=f"{fits[1]['train_top1']:.3f}")
    outer.close()
    domain = domain_of(np.concatenate(dom_vals), np.concatenate(dom_widths))
    del dom_vals

    # Held-out evaluation on the final learner's own state distribution (per role: the
    # states that role's network is queried on), and on fresh iteration-0 states.
    t_eval = time.perf_counter()
    eval_rng = np.random.default_rng([seed, 7919])
    ev_states, ev_widths, ev_info = collect_rollout_states(
        policy_for, eval_samples, eval_rng, cfg, road, cap=cap, progress=progress,
        lane_width_range=lane_width_range, augment=augment, straddle=straddle)
    iter0, iter0_w = sample_domain_states(max(1, eval_samples // 2), eval_rng, cfg, road,
                                          lane_width_range)
    lab0 = label_grouped(iter0, iter0_w, (0, 1), cfg, road, progress=progress, expert=expert,
                         desc="  held-out (iteration-0 family)")
    final, final_iter0, held = {}, {}, {}
    regions, regions_iter0 = {}, {}
    for r in (0, 1):
        lab = label_grouped(ev_states[r], ev_widths[r], (r,), cfg, road, progress=progress,
                            expert=expert, desc=f"  held-out {ROLES[r]}")[r]
        held[r] = lab
        ch = _choose_grouped(policy_for, lab.states, ev_widths[r], r, road)
        ch0 = _choose_grouped(policy_for, iter0, iter0_w, r, road)
        final[ROLES[r]] = agreement_metrics(ch, lab, profiles)
        final_iter0[ROLES[r]] = agreement_metrics(ch0, lab0[r], profiles)
        regions[ROLES[r]] = per_region_metrics(ch, lab, ev_widths[r], profiles, half_width)
        regions_iter0[ROLES[r]] = per_region_metrics(ch0, lab0[r], iter0_w, profiles,
                                                     half_width)
    if save_data is not None:
        np.savez_compressed(
            save_data, **{k: np.concatenate(v) for k, v in raw.items()},
            heldout_states0=held[0].states, heldout_y0=held[0].choice,
            heldout_q0=held[0].q, heldout_w0=ev_widths[0], heldout_states1=held[1].states,
            heldout_y1=held[1].choice, heldout_q1=held[1].q, heldout_w1=ev_widths[1],
            iter0_states=iter0, iter0_w=iter0_w, iter0_y0=lab0[0].choice,
            iter0_y1=lab0[1].choice)
    eval_seconds = time.perf_counter() - t_eval
    total = time.perf_counter() - t_start

    import torch as _t

    metrics = {
        "seed": seed,
        "iterations": iterations,
        "samples_per_iteration": samples_per_iteration,
        "epochs": epochs,
        "final_epochs": final_epochs,
        "hidden": list(hidden),
        "n_features": n_features(cfg, version),
        "feature_version": version,
        "record_cap_per_call": cap,
        "lane_width_range": None if lane_width_range is None else list(lane_width_range),
        "rollout_lateral_augment": augment,
        "rollout_straddling_vehicles": straddle,
        "domain": domain,
        "history": history,
        "heldout_final_distribution": final,
        "heldout_final_distribution_info": ev_info,
        "heldout_iteration0_family": final_iter0,
        "heldout_per_region": regions,
        "heldout_iteration0_per_region": regions_iter0,
        "target_top1": 0.95,
        "meets_target": {k: bool(v["top1"] >= 0.95) for k, v in final.items()},
        "expert_label_seconds": label_seconds,
        "expert_labelled_states": n_labelled,
        "expert_label_ms_per_state_and_role": 1e3 * label_seconds / max(1, 2 * n_labelled),
        "eval_seconds": eval_seconds,
        "training_seconds_total": total,
        "fingerprint": fp,
        "fingerprint_digest": fingerprint_digest(fp),
        "environment": {"python": platform.python_version(), "torch": _t.__version__,
                        "numpy": np.__version__, "cpus": os.cpu_count(),
                        "machine": platform.machine()},
        "command": "lfgc-opt train-policies " + " ".join(
            [f"--iterations {iterations}", f"--samples {samples_per_iteration}",
             f"--epochs {epochs}", f"--final-epochs {final_epochs}",
             f"--hidden {','.join(map(str, hidden))}", f"--batch-size {batch_size}",
             f"--lr {lr:g}", f"--seed {seed}",
             "--lane-widths " + ("road" if lane_width_range is None else
                                 ",".join(f"{v:g}" for v in lane_width_range))]),
        "batch_size": batch_size,
        "lr": lr,
    }
    if write:
        training = {"seed": seed, "iterations": iterations,
                    "samples_per_iteration": samples_per_iteration,
                    "heldout_top1": {k: v["top1"] for k, v in final.items()}}
        metrics["sha256"] = _save_models(out_dir, fits, hidden, fp, version, domain, training)
        (out_dir / "model_card.json").write_text(json.dumps(metrics, indent=2) + "\n")
        metrics = mark_exact_regions(out_dir)
    return metrics


def exact_regions_from(metrics: dict, threshold: float = REGION_MIN_AGREEMENT) -> list:
    """Regions (:data:`REGIONS`) whose closed-loop held-out first-control agreement is
    below ``threshold`` for either role (see :data:`REGION_MIN_AGREEMENT`)."""
    out = []
    per = metrics.get("heldout_per_region", {})
    for region in REGIONS:
        vals = [per[role][region]["all"]["first_control_agreement"]
                for role in per if region in per[role]]
        if vals and min(vals) < threshold:
            out.append(region)
    return out


def mark_exact_regions(model_dir, threshold: float = REGION_MIN_AGREEMENT) -> dict:
    """Write ``exact_regions`` (:func:`exact_regions_from` the card's held-out numbers)
    into both model files of ``model_dir``, then refresh the card (``exact_regions``,
    ``region_min_agreement``, ``sha256``, ``MODEL_CARD.md``). Returns the card."""
    import torch

    model_dir = Path(model_dir)
    card = json.loads((model_dir / "model_card.json").read_text())
    regions = exact_regions_from(card, threshold)
    digests = {}
    for name in MODEL_FILES.values():
        path = model_dir / name
        payload = torch.load(path, map_location="cpu", weights_only=True)
        payload["exact_regions"] = list(regions)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(path)
        digests[name] = sha256_of(path)
    card["exact_regions"] = regions
    card["region_min_agreement"] = threshold
    card["sha256"] = digests
    (model_dir / "model_card.json").write_text(json.dumps(card, indent=2) + "\n")
    (model_dir / "MODEL_CARD.md").write_text(model_card_markdown(card))
    return card


class _LearnerOnRoads:
    """``learner(road) -> LearnedPolicy`` of fixed fits, one policy per lane width."""

    def __init__(self, fits, cfg):
        self.fits, self.cfg, self.cache = dict(fits), cfg, {}

    def __call__(self, road_w):
        if road_w.lane_width not in self.cache:
            self.cache[road_w.lane_width] = policy_from_fits(self.fits, self.cfg, road_w)
        return self.cache[road_w.lane_width]


def _choose_grouped(policy_for, states, widths, role, road):
    """The learner's choice for states on roads of different lane widths."""
    out = np.empty(len(states), np.int64)
    for w in np.unique(widths):
        sel = np.asarray(widths) == w
        out[sel] = policy_for(road_with(road, w)).choose(states[sel], role)
    return out


def _save_models(folder, fits, hidden, fp, version, domain, training) -> dict:
    """Write ``leader.pt`` / ``follower.pt``; returns their SHA-256 ``{file: hex}``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    digests = {}
    for r in (0, 1):
        f = fits[r]
        name = MODEL_FILES[ROLES[r]]
        save_model(folder / name, role=ROLES[r], state_dict=f["state_dict"], hidden=hidden,
                   feature_mean=f["feature_mean"], feature_std=f["feature_std"],
                   fingerprint=fp, training=training, feature_version=version, domain=domain)
        digests[name] = sha256_of(folder / name)
    if training.get("complete") is False:  # a checkpoint: no model card, only checksums
        (folder / "sha256.json").write_text(json.dumps(digests, indent=2) + "\n")
    return digests


# --------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="lfgc-opt train-policies",
        description="Train the leader/follower policy networks by DAgger on the exact game "
                    "(default configuration LFGCConfig() and the lane geometry of the LF "
                    "scenarios) and write leader.pt, follower.pt and the model card.")
    p.add_argument("--out-dir", type=Path, default=None,
                   help="output folder (default: the shipped models folder, lfgc_opt.models)")
    p.add_argument("--iterations", type=positive_int, default=5,
                   help="DAgger iterations (default 5)")
    p.add_argument("--samples", type=positive_int, default=90000,
                   help="new states per iteration, each labelled for both roles "
                        "(default 90000)")
    p.add_argument("--epochs", type=positive_int, default=6,
                   help="training epochs per iteration, warm-started (default 6)")
    p.add_argument("--final-epochs", type=positive_int, default=None,
                   help="epochs in the last iteration (default 4 x --epochs)")
    p.add_argument("--eval-samples", type=positive_int, default=None,
                   help="held-out states per role (default samples / 3)")
    p.add_argument("--hidden", type=str, default=",".join(map(str, DEFAULT_HIDDEN)),
                   help="hidden layer widths, comma separated (default 96,96,96,96,96)")
    p.add_argument("--batch-size", type=positive_int, default=1024,
                   help="minibatch size (default 1024)")
    p.add_argument("--lr", type=positive_float, default=3e-3,
                   help="peak learning rate (default 3e-3)")
    p.add_argument("--save-data", type=Path, default=None,
                   help="also write the aggregated data set to this .npz file")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument("--lane-widths", type=str, default="3.0,4.5",
                   help="range of training lane widths 'lo,hi' in m (lane-normalised "
                        "features; default 3.0,4.5), or 'road' for the LF road's 3.7 m only")
    p.add_argument("--checkpoints", action="store_true",
                   help="also write each DAgger round's networks to OUT_DIR/checkpoints/")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    return p


def parse_hidden(text: str) -> tuple[int, ...]:
    """``--hidden``: comma-separated layer widths, each an integer >= 1, at least one."""
    parts = [h.strip() for h in text.split(",")]
    try:
        hidden = tuple(int(h) for h in parts)
    except ValueError:
        raise CLIError(f"--hidden {text!r} must be comma-separated integers >= 1, e.g. "
                       f"96,96") from None
    if not hidden or any(h < 1 for h in hidden):
        raise CLIError(f"--hidden {text!r}: every layer width must be an integer >= 1")
    if any(h > 100_000 for h in hidden):
        raise CLIError(f"--hidden {text!r}: layer widths above 100000 are not plausible")
    return hidden


def main(argv=None) -> int:
    """``lfgc-opt train-policies`` / ``python -m lfgc_opt.learning.training``: errors are one line
    ``error: ...`` (exit status 2), ``--debug`` shows the traceback."""
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    hidden = parse_hidden(args.hidden)
    if args.out_dir is not None:
        writable_dir("--out-dir", args.out_dir)
    if args.save_data is not None:
        writable_file("--save-data", args.save_data)
    lw_range = None
    if args.lane_widths.strip() != "road":
        try:
            lo, hi = (float(v) for v in args.lane_widths.split(","))
        except ValueError:
            raise CLIError(f"--lane-widths must be 'lo,hi' in m or 'road', got "
                           f"{args.lane_widths!r}") from None
        if not 0 < lo <= hi:
            raise CLIError(f"--lane-widths must be 'lo,hi' with 0 < lo <= hi, got "
                           f"{args.lane_widths!r}")
        lw_range = (lo, hi)
    m = train_policies(args.out_dir, iterations=args.iterations,
                       samples_per_iteration=args.samples, epochs=args.epochs, seed=args.seed,
                       eval_samples=args.eval_samples, hidden=hidden,
                       final_epochs=args.final_epochs, batch_size=args.batch_size, lr=args.lr,
                       save_data=args.save_data, progress=not args.no_progress,
                       lane_width_range=lw_range, checkpoints=args.checkpoints)
    out = args.out_dir or default_model_dir()
    for role, v in m["heldout_final_distribution"].items():
        print(f"{role:8s}: top-1 {100 * v['top1']:.2f} %  up to ties "
              f"{100 * v['top1_up_to_ties']:.2f} %  control MAE {v['first_control_mae']:.4f}"
              f" m/s^2  mean regret {v['regret_mean']:.4f}")
    print(f"training time {m['training_seconds_total'] / 60:.1f} min; models in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
