"""Randomised forced-merge campaign: the LFGC and its baselines on generated scenarios.

    lfgc-opt campaign --n 1000 --variants lfgc,cv-prediction,frozen-belief,rule-based \
        --seed 0 --out results/campaign --backend processes --workers 2 \
        --config experiments/configs/default.json

(``python experiments/campaign.py`` is the same command with the same flags.)

Every variant runs on the same scenarios (episode i of every variant has the same seed).
Re-running the same command resumes: finished episodes (rows of <out>/episodes.csv) are
skipped; a larger --n extends the campaign. Prints the table (success / fail-to-merge /
collision rates with 95 % Wilson intervals, merge time and compute time per step) and
writes <out>/summary.json (lfgc_opt.campaign.write_summary) and <out>/report.json.

Distributed: start `dask scheduler` and `dask worker tcp://HOST:8786 --nthreads 1` on the
machines (with this package installed), then pass --backend dask --address tcp://HOST:8786.

Other modes:
    --compare OTHER_OUT     compare the per-episode results of --out and OTHER_OUT
                            (deterministic keys: everything but the wall-clock times)
    --replay EPISODE_ID     re-run one recorded episode in this process, print its
                            decisions and write <out>/replay-<id>.png
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

from ..campaign import load_results, load_spec, make_specs, run_campaign, summarize
from ..registry import CONTROLLER_ALIASES, is_controller_name
from ..reporting import format_table, write_json
from ..validation import (
    ArgumentParser,
    CLIError,
    LFGCInputError,
    existing_dir,
    nonnegative_int,
    positive_int,
    run_cli,
    writable_dir,
)
from .campaign_episode import (
    TABLE_COLUMNS,
    VARIANTS,
    campaign_table,
    compare_rows,
    episode_fn,
    fallback_table,
    run_spec,
    split_params,
)

#: the default campaign family, experiments/configs/default.json of the source checkout
#: (not installed with the package: elsewhere pass --config)
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "experiments" / "configs" / "default.json"


CONFIG_KEYS = ("scenario", "policy", "driver_policy", "policy_dir", "nlp_time_budget",
               "config", "refine")


def load_config(path) -> dict:
    """Spec params from a config file: the 'scenario' ranges plus the options. A missing,
    malformed or misshapen file raises :class:`CLIError` naming the file."""
    try:
        with open(path) as f:
            raw = json.load(f)
    except FileNotFoundError:
        raise CLIError(f"--config {str(path)!r} does not exist") from None
    except json.JSONDecodeError as exc:
        raise CLIError(f"--config {str(path)!r} is not valid JSON ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CLIError(f"--config {str(path)!r} cannot be read ({exc})") from None
    if not isinstance(raw, dict):
        raise CLIError(f"--config {str(path)!r} must hold a JSON object with keys "
                       f"{', '.join(CONFIG_KEYS)}, got a {type(raw).__name__}")
    unknown = sorted(k for k in set(raw) - set(CONFIG_KEYS) if not k.startswith("_"))
    if unknown:
        raise CLIError(f"--config {str(path)!r}: unknown key(s) {unknown}; expected "
                       f"{', '.join(CONFIG_KEYS)} (keys starting with '_' are comments)")
    scenario = raw.get("scenario", {})
    if not isinstance(scenario, dict):
        raise CLIError(f"--config {str(path)!r}: 'scenario' must be an object of ranges, got "
                       f"{scenario!r}")
    params = dict(scenario)
    for key in CONFIG_KEYS[1:]:  # the options of lfgc_opt.experiments.campaign_episode
        if key in raw:
            params[key] = raw[key]
    try:
        split_params(params)  # validate now, not in 1000 workers
    except (LFGCInputError, TypeError, ValueError) as exc:
        raise CLIError(f"--config {str(path)!r}: {exc}") from None
    return params


def check_policy_dir(path) -> str:
    """``--policy-dir``: a folder whose leader.pt / follower.pt load for LFGCConfig()
    (checked once here, not per episode)."""
    from ..config import LFGCConfig
    from ..learning.learned import LearnedPolicy
    from ..road import MergeRoad

    folder = existing_dir("--policy-dir", path).resolve()
    LearnedPolicy.load(folder, LFGCConfig(), MergeRoad())
    return str(folder)


def check_dask_address(address: str, timeout: float = 5.0) -> None:
    """A ``tcp://host:port`` scheduler must accept a connection within ``timeout`` s."""
    url = urlparse(address if "://" in address else f"tcp://{address}")
    if not url.hostname or not url.port:
        raise CLIError(f"--address {address!r} must look like tcp://HOST:PORT")
    try:
        with socket.create_connection((url.hostname, url.port), timeout=timeout):
            pass
    except OSError as exc:
        raise CLIError(f"--address {address!r}: no dask scheduler reachable "
                       f"({exc.strerror or exc})") from None


FALLBACK_COLUMNS = [("variant", "variant"), ("reason", "optimisation fallback"),
                    ("steps", "steps"), ("count", "count"), ("rate", "rate"),
                    ("rate_excl_sampled", "rate excl. sampled fallbacks")]


def print_table(out: Path, echo=print) -> dict:
    summary = summarize(out)
    rows = campaign_table(summary)
    echo(format_table(rows, TABLE_COLUMNS))
    fb = fallback_table([r for r in load_results(out) if r["status"] == "ok"])
    if fb:
        echo("")
        echo(format_table(fb, FALLBACK_COLUMNS))
    return {"summary": summary, "table": rows, "fallbacks": fb}


def cmd_compare(out: Path, other: Path) -> int:
    cmp = compare_rows(load_results(out), load_results(other))
    print(f"{cmp['common']} common episodes, {cmp['identical']} identical on the "
          f"deterministic keys, {len(cmp['differing'])} differ"
          + (f": {cmp['differing'][:20]}" if cmp["differing"] else "")
          + f"; only in {out}: {len(cmp['only_a'])}, only in {other}: {len(cmp['only_b'])}")
    return 0 if not cmp["differing"] and cmp["common"] else 1


def cmd_replay(out: Path, episode_id: str) -> int:
    from ..sim.plotting import plot_episode

    try:
        spec = load_spec(out, episode_id)
    except KeyError as exc:
        raise CLIError(str(exc).strip("'\"")) from None
    scenario, controller, r = run_spec(spec, keep_diagnostics=True)
    print(f"{episode_id}: variant {spec.variant}, seed {spec.seed}")
    for s in scenario.vehicles:
        print(f"  vehicle {s.vehicle_id}: x={s.x:.1f} v={s.v:.1f} lane {s.lane} {s.driver}"
              f"{f' T={s.T:.2f}' if s.driver.startswith('idm') else ''}"
              f"{'' if s.interacting else ' (environment)'}")
    print(f"  ego: x=0 v={scenario.ego_v:.1f}; lane end at {scenario.road.accel_lane_end:.1f} m")
    for d in r.diagnostics:
        b = " ".join(f"{k}:{v:.2f}" for k, v in sorted(d.beliefs.items()))
        print(f"  t={d.time:5.1f} {d.lateral_plan:<9} {b} {'FALLBACK' if d.fallback else ''}")
    print(f"  -> {r.outcome}, slot {r.merge_slot}, t_merge {r.merge_time}, min gap "
          f"{r.min_gap:.2f} m, collided with {r.info.get('collided_with')}")
    fig = plot_episode(r, scenario.road, out / f"replay-{episode_id}.png",
                       title=f"{episode_id} (seed {spec.seed}): {r.outcome}, slot {r.merge_slot}")
    print(f"  figure: {fig}")
    return 0


def add_arguments(p) -> None:
    """The flags of ``lfgc-opt campaign`` (and experiments/campaign.py) on parser ``p``."""
    p.add_argument("--n", type=positive_int, default=1000,
                   help="episodes per variant (default 1000)")
    p.add_argument("--variants", default="lfgc,cv-prediction,frozen-belief,rule-based",
                   help=f"comma-separated, from {', '.join(VARIANTS)} (aliases: "
                        f"{', '.join(f'{a} = {c}' for a, c in CONTROLLER_ALIASES.items())})")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="master seed (default 0)")
    p.add_argument("--out", default="results/campaign", help="campaign folder")
    p.add_argument("--backend", default="processes", choices=["processes", "serial", "dask"])
    p.add_argument("--address", default=None, help="dask scheduler, e.g. tcp://host:8786 "
                   "(default: a local cluster with --workers workers)")
    p.add_argument("--workers", type=positive_int, default=2,
                   help="worker processes (default 2)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="scenario family (JSON)")
    p.add_argument("--policy-dir", default=None,
                   help="folder with leader.pt/follower.pt to use instead of the shipped models")
    p.add_argument("--trust-models", action="store_true",
                   help="load --policy-dir files without checking their sha256 against the "
                        "folder's model_card.json (own files; sets LFGC_TRUST_MODEL_FILES=1 "
                        "for the worker processes)")
    p.add_argument("--nlp-time-budget", type=float, default=None, metavar="SECONDS",
                   help="wall-clock budget per NLP solve of the refined / optimised variants "
                   "(default: theirs, 50 / 80 ms; a large value, e.g. 10, makes their "
                   "outcomes independent of the machine's load)")
    p.add_argument("--retry-errors", action="store_true", help="re-run episodes that raised")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--compare", metavar="OTHER_OUT", help="compare --out with another campaign")
    p.add_argument("--replay", metavar="EPISODE_ID", help="re-run one episode of --out")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")


def build_parser(prog: str = "lfgc-opt campaign") -> ArgumentParser:
    p = ArgumentParser(prog=prog, description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return p


def main(argv=None) -> int:
    """Errors are one line ``error: ...`` (exit status 2); ``--debug`` or ``LFGC_DEBUG=1``
    shows the traceback."""
    return run_cli(lambda a: run(build_parser().parse_args(a)), argv)


def run(args, p=None) -> int:
    """Run the campaign of the parsed flags ``args`` (``p``: the parser, for usage errors)."""
    p = p or build_parser()
    out = Path(args.out)
    if args.compare:
        existing_dir("--out", out)
        return cmd_compare(out, existing_dir("--compare", args.compare))
    if args.replay:
        existing_dir("--out", out)
        return cmd_replay(out, args.replay)

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not variants:
        p.error(f"--variants {args.variants!r} names no variant; expected some of "
                f"{', '.join(VARIANTS)}")
    bad = [v for v in variants if not is_controller_name(v)]
    if bad:
        p.error(f"unknown variant(s) {bad}; expected some of {', '.join(VARIANTS)}")
    if args.address and args.backend != "dask":
        p.error(f"--address {args.address!r} needs --backend dask")
    params = load_config(args.config)
    if args.trust_models:
        os.environ["LFGC_TRUST_MODEL_FILES"] = "1"
    if args.policy_dir:
        params["policy_dir"] = check_policy_dir(args.policy_dir)
    elif params.get("policy_dir"):
        params["policy_dir"] = check_policy_dir(params["policy_dir"])
    if args.address:
        check_dask_address(args.address)
    writable_dir("--out", out)
    if args.nlp_time_budget is not None:
        params["nlp_time_budget"] = args.nlp_time_budget
        try:
            split_params(params)
        except LFGCInputError as exc:
            raise CLIError(f"--nlp-time-budget: {exc}") from None
    specs = make_specs(variants, args.n, seed=args.seed, params=params)
    t0 = time.perf_counter()
    res = run_campaign(specs, episode_fn, out, backend=args.backend, workers=args.workers,
                       address=args.address, progress=not args.no_progress,
                       retry_errors=args.retry_errors)
    wall = time.perf_counter() - t0
    print(f"{res.done} episodes run ({res.errors} errors), {res.skipped} already done, "
          f"in {wall:.1f} s with backend {args.backend} ({args.workers} workers)")
    report = print_table(out)
    write_json(out / "report.json", {
        "command": {"n": args.n, "variants": variants, "seed": args.seed,
                    "backend": args.backend, "workers": args.workers,
                    "address": args.address, "config": args.config},
        "params": params, "run": {"done": res.done, "skipped": res.skipped,
                                  "errors": res.errors, "wall_time_s": wall},
        "table": report["table"], "fallbacks": report["fallbacks"],
    })
    print(f"summary: {res.summary_path}; report: {out / 'report.json'}")
    return 0 if res.errors == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
