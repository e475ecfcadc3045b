"""``mcts-gait bench objective``: does the planner lose to a trot under its own objective?

From mid-trot roots (the benchmark's walking and just-pushed robots at four swing phases), each
plan is scored exactly — its own condensed QP plus the swing-time cost, the objective every
rollout of the search estimates — against the best *trot-like* schedule of the same horizon: every
sequence over the diagonal-trot alphabet (all feet down, FL+RR swinging, FR+RL swinging) that the
timing rules allow from the root, with the two pairs never swinging together (duty 0.5 … 1, any
phase and swing time), enumerated and scored the same way. If the trot scores lower, the search
fails to find what its objective prefers; if the plan scores lower but walks worse, the objective
does not reward what makes the trot good in closed loop.
"""

from __future__ import annotations

import dataclasses
import itertools
import json

import jax
import numpy as np

from mcts_gait.bench_qp import walking_root
from mcts_jax import contact, exhaustive, search
from mpc_jax.config import ConfigError, from_dict, parse_overrides
from mpc_jax.mpc import MPCSetup

STANCE = int(contact.contact_index(np.array([True, True, True, True])))
PAIR_A = int(contact.contact_index(np.array([False, True, True, False])))   # FL, RR swing
PAIR_B = int(contact.contact_index(np.array([True, False, False, True])))   # FR, RL swing


def trot_like_sequences(timers: contact.ContactState, config: search.PlannerConfig) -> np.ndarray:
    """[S, H] the trot-like sequences the timing rules allow from ``timers``."""
    candidates = np.array(list(itertools.product((STANCE, PAIR_A, PAIR_B), repeat=config.depth)),
                          np.int32)
    ok = np.asarray(exhaustive.allowed(timers, jax.numpy.asarray(candidates), config))
    return candidates[ok]


def _duty(sequence: np.ndarray) -> float:
    return float(np.mean(contact.CONTACTS[sequence]))


def compare(root: search.Root, config: search.PlannerConfig, setup: MPCSetup,
            seed: int) -> dict:
    """The plan's exact cost and the best trot-like schedule's, from one root."""
    result = search.plan(jax.random.key(seed), root, config=config, setup=setup)
    planned = np.asarray(contact.contact_index(result.sequence), np.int32)
    trots = trot_like_sequences(root.timers, config)
    scored = exhaustive.exact_costs(root, np.concatenate([planned[None], trots]), config, setup)
    plan_cost, trot_costs = float(scored[0]), scored[1:]
    best = int(np.argmin(trot_costs)) if len(trots) else None
    return {"plan_cost": plan_cost, "plan_duty": _duty(planned),
            "plan_sequence": planned.tolist(), "plan_predicted": float(result.cost),
            "trot_count": int(len(trots)),
            "best_trot_cost": float(trot_costs[best]) if best is not None else None,
            "best_trot_duty": _duty(trots[best]) if best is not None else None,
            "best_trot_sequence": trots[best].tolist() if best is not None else None,
            "plan_over_best_trot": plan_cost / float(trot_costs[best])
            if best is not None else None}


def roots(setup: MPCSetup) -> list[tuple[str, search.Root]]:
    """Mid-trot roots: the benchmark's robot (walking, or just pushed at +0.6 m/s lateral) with
    FR+RL in swing for 0.04 … 0.28 s and FL+RR in stance."""
    out = []
    for push in (0.0, 0.6):
        problem, _ = walking_root(setup, push)
        for swing in (0.04, 0.12, 0.20, 0.28):
            timers = contact.ContactState.create([True, False, False, True],
                                                 swing_time=[0.0, swing, swing, 0.0],
                                                 stance_time=[0.16 + swing, 0, 0, 0.16 + swing])
            out.append((f"{'pushed' if push else 'walking'} {swing:.2f}",
                        search.Root(problem, timers)))
    return out


def run(setup: MPCSetup, rollouts: tuple[int, ...],
        planner: search.PlannerConfig | None = None) -> dict:
    """Compares plan and best trot from every root, for each M (other settings: ``planner``)."""
    planner = search.PlannerConfig() if planner is None else planner
    report = {"device": jax.devices()[0].device_kind, "planner": dataclasses.asdict(planner),
              "rows": []}
    print(f"{'root':<12} {'M':>4} {'plan cost':>10} {'duty':>5} {'best trot':>10} {'duty':>5} "
          f"{'plan/trot':>9} {'trots':>6}")
    for m in rollouts:
        config = dataclasses.replace(planner, rollouts=m)
        for i, (name, root) in enumerate(roots(setup)):
            row = {"root": name, "rollouts": m, **compare(root, config, setup, i)}
            report["rows"].append(row)
            print(f"{name:<12} {m:>4} {row['plan_cost']:>10.3f} {row['plan_duty']:>5.2f} "
                  f"{row['best_trot_cost']:>10.3f} {row['best_trot_duty']:>5.2f} "
                  f"{row['plan_over_best_trot']:>9.3f} {row['trot_count']:>6}", flush=True)
        ratios = [r["plan_over_best_trot"] for r in report["rows"] if r["rollouts"] == m]
        print(f"M = {m}: plan/best trot median {np.median(ratios):.3f}, the trot lower on "
              f"{sum(r > 1 for r in ratios)} of {len(ratios)} roots", flush=True)
    return report


def main(args) -> None:
    setup = MPCSetup() if args.setup is None else args.setup
    overrides = parse_overrides(args.set or [])
    unknown = set(overrides) - {"planner"}
    if unknown:
        raise ConfigError(f"--set: only planner.* keys apply here, got {sorted(unknown)}")
    planner = from_dict(search.PlannerConfig, overrides.get("planner", {}),
                        source="--set")
    report = run(setup, tuple(args.rollouts), planner)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.json}")
