"""The human-readable model card (models/MODEL_CARD.md) of a DAgger run's metrics.
"""

from __future__ import annotations

import json

from .training_data import REGION_MIN_AGREEMENT, WIDTH_BINS


# --------------------------------------------------------------------------- model card
def model_card_markdown(m: dict) -> str:
    """Human-readable model card from the metrics dict."""
    fin, it0 = m["heldout_final_distribution"], m["heldout_iteration0_family"]
    lines = [
        "# Model card: LFGC leader / follower policy networks",
        "",
        "Imitation of the exact leader-follower game (eqs. (8)-(11) "
        "`eq:lf_leader_opt_act`-`eq:lf_Q_follower` of the paper) by DAgger (eqs. (12)-(13) "
        "`eq:dataset_aggregation`)",
        "(`lfgc_opt/learning/training.py`); one MLP per role, "
        f"{m['n_features']} relative features -> {' -> '.join(map(str, m['hidden']))} (ReLU)"
        " -> 81 logits (vehicle k's trajectories). Files: `leader.pt`, `follower.pt`.",
        "",
        f"Regenerate: `{m['command']}` (or `python -m lfgc_opt.learning.training ...`).",
        "",
        "## Held-out agreement with the expert",
        "",
        "States from the final learner's own closed-loop distribution (one more rollout",
        "round after training with a separate seed, never trained on; per role, the states",
        "that role's network was queried on). *Top-1* compares with the expert's",
        "tie-broken choice (the headline number); *up to ties* counts a choice whose Q value",
        "is within 1e-9 (relative) of the best. Regret = Q(expert choice) - Q(learned choice)",
        "from `solve_pair_games`' `q_k`. Control MAE = mean |first acceleration learned -",
        "first acceleration expert| in m/s^2.",
        "",
        "| role | states | top-1 | top-1 up to ties | first-control agreement | "
        "control MAE [m/s^2] | mean regret | p99 regret | max regret | target >= 95 % |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for role, v in fin.items():
        lines.append(
            f"| {role} | {v['n']} | {100 * v['top1']:.2f} % | {100 * v['top1_up_to_ties']:.2f} %"
            f" | {100 * v['first_control_agreement']:.2f} % | {v['first_control_mae']:.4f} | "
            f"{v['regret_mean']:.4f} | {v['regret_p99']:.3f} | {v['regret_max']:.2f} | "
            f"{'met' if v['top1'] >= m['target_top1'] else 'NOT met'} |")
    lines += [
        "",
        "Same metrics on fresh states of the iteration-0 scenario family:",
        "",
        "| role | states | top-1 | top-1 up to ties | control MAE [m/s^2] | mean regret |",
        "|---|---|---|---|---|---|",
    ]
    for role, v in it0.items():
        lines.append(f"| {role} | {v['n']} | {100 * v['top1']:.2f} % | "
                     f"{100 * v['top1_up_to_ties']:.2f} % | {v['first_control_mae']:.4f} | "
                     f"{v['regret_mean']:.4f} |")
    lines += _domain_and_region_lines(m)
    lines += [
        "",
        "## Training data per DAgger iteration",
        "",
        "Every new state is labelled by the expert for both roles; the rollout states are half",
        "from the leader network's queries and half from the follower's.",
        "",
        "| iteration | source | new states per role | aggregate per role | rollout episodes |"
        " learner top-1 before retraining (leader / follower) | train top-1 (leader / "
        "follower) | seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for h in m["history"]:
        pre = "-"
        if "leader_pre_train" in h:
            pre = (f"{100 * h['leader_pre_train']['top1']:.2f} % / "
                   f"{100 * h['follower_pre_train']['top1']:.2f} %")
        eps = h.get("rollouts", {}).get("episodes", "-")
        lines.append(
            f"| {h['iteration']} | {h['source']} | {h['leader_new_samples']} | "
            f"{h['leader_aggregate_samples']} | {eps} | {pre} | "
            f"{100 * h['leader_train_top1']:.2f} % / {100 * h['follower_train_top1']:.2f} % | "
            f"{h['seconds']:.0f} |")
    lines += [
        "",
        "## Cost and reproducibility",
        "",
        f"- training time (from scratch, everything incl. evaluation): "
        f"{m['training_seconds_total'] / 60:.1f} min on {m['environment']['cpus']} CPUs "
        f"(torch {m['environment']['torch']}, one torch thread);",
        f"- expert labelling: {m['expert_label_seconds']:.0f} s, "
        f"{m['expert_labelled_states']} states, {m['expert_label_ms_per_state_and_role']:.2f} ms"
        " per state and role (both roles from one evaluation of the reward matrices);",
        f"- seed {m['seed']}; iterations {m['iterations']}; {m['samples_per_iteration']} new"
        f" states per iteration; {m['epochs']} epochs per round (warm start), "
        f"{m['final_epochs']} in the last; batch {m.get('batch_size', '-')}, "
        f"peak learning rate {m.get('lr', '-')} (Adam, one-cycle schedule).",
        "",
        "## Configuration fingerprint",
        "",
        f"Digest `{m['fingerprint_digest']}`. Loading checks every entry except",
        "`road.accel_lane_end`, `road.n_main_lanes` and `library.dt_fine` (the road enters",
        "the features only as the ego's distance to the lane end; the game involves only the",
        "acceleration lane and the target lane and samples at dT); a `road.lane_width_range`",
        "accepts every lane width inside it.",
        "",
        "```json",
        json.dumps(m["fingerprint"], indent=1),
        "```",
        "",
    ]
    return "\n".join(lines)


def _pct(v) -> str:
    return f"{100 * v:.1f} %"


def _domain_and_region_lines(m: dict) -> list[str]:
    """Model-card sections: training domain, per-region agreement, checksums."""
    lines: list[str] = []
    regions = m.get("heldout_per_region")
    if regions:
        lines += [
            "",
            "## Held-out agreement per region",
            "",
            "Same held-out states, split by the interacting vehicle's lateral position "
            "(vehicle half width h, lane width w: *acceleration lane* y_k <= w/2 - h, "
            "*straddling* the marking |y_k - w/2| < h, *target lane* up to 1.5 w, *beyond*) "
            "and lane width. Each cell: top-1 / top-1 up to ties / first-control agreement "
            "(n states).",
            "",
            "| role | held-out set | region | all widths | "
            + " | ".join(b[0] for b in WIDTH_BINS) + " |",
            "|---|---|---|---|" + "---|" * len(WIDTH_BINS),
        ]
        for source, key in (("closed-loop", "heldout_per_region"),
                            ("iteration-0 family", "heldout_iteration0_per_region")):
            for role, per in m.get(key, {}).items():
                for region, cells in per.items():
                    row = [role, source, region]
                    for width in ("all", *(b[0] for b in WIDTH_BINS)):
                        v = cells.get(width)
                        row.append("-" if v is None else
                                   f"{_pct(v['top1'])} / {_pct(v.get('top1_up_to_ties', 0))}"
                                   f" / {_pct(v['first_control_agreement'])} (n={v['n']})")
                    lines.append("| " + " | ".join(row) + " |")
    dom = m.get("domain")
    if dom:
        lines += [
            "",
            "## Training domain (out-of-domain queries go to the exact game)",
            "",
            "Range of each quantity over every training state (`lfgc_opt.learning.learned."
            "DOMAIN_FEATURES`); `LearnedPolicy` answers a pair state outside any range "
            "(widened by `DOMAIN_MARGIN` = 2 % of the span) by the exact game, and counts it "
            "in `LearnedPolicy.diagnostics`. dx and d_end are clipped like features 0 and 1: "
            "a range reaching the clip bound accepts everything beyond it.",
            "",
            "| quantity | min | max |",
            "|---|---|---|",
        ]
        for k, (lo, hi) in dom.items():
            lines.append(f"| {k} | {lo:.3f} | {hi:.3f} |")
        lines += ["", "Not covered: vehicle footprints other than the configured "
                  "length x width (the pair state carries no size; `geometry.length` / "
                  "`width` are in the fingerprint)."]
    if "exact_regions" in m:
        regs = m["exact_regions"]
        lines += [
            "",
            "## Regions answered by the exact game",
            "",
            f"Regions whose closed-loop held-out first-control agreement is below "
            f"{100 * m.get('region_min_agreement', REGION_MIN_AGREEMENT):.0f} % for either "
            f"role: **{', '.join(regs) if regs else 'none'}**. `LearnedPolicy` answers k "
            "there by the exact game even inside the domain (`exact_regions=()` trusts the "
            "networks everywhere in the domain: faster, less faithful there).",
        ]
    if m.get("sha256"):
        lines += ["", "## Checksums (SHA-256)", ""]
        lines += [f"- `{k}`: `{v}`" for k, v in m["sha256"].items()]
    return lines
