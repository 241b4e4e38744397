"""A Gymnasium loop with and without the safety shield: safe rate of a random / RL-style policy on the pendulum.

    .venv/bin/python examples/gym_shield.py [--episodes 200] [--policy random|noisy-linear] [--json out.json]

The env is ``ddscbf_gp.gym.SystemEnv`` (the pendulum SDE, Euler–Maruyama through the system's sampler,
6.5 s episodes from uniform states of {h ≥ 0.1}); an episode is safe when it never leaves C. The same
seeded episodes (initial states and noise) are run with no shield, with the CBF shield and with the
DDSCBF-GP shield (a GP and Lederer margin fitted once with ``ddscbf_gp.learn``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ddscbf_gp import Shield, learn, load_system
from ddscbf_gp.gym import SafetyShield, SystemEnv
from ddscbf_gp.stats import wilson


def make_policy(kind: str, env, seed: int):
    """``random``: uniform in U; ``noisy-linear``: an RL-style stochastic policy u ~ N(−K x, 2²), K = 0.75 m g l."""
    rng = np.random.default_rng(seed)
    if kind == "random":
        env.action_space.seed(seed)
        return lambda obs: env.action_space.sample()
    if kind == "noisy-linear":
        return lambda obs: np.array([-5.25 * obs[0] + 2.0 * rng.standard_normal()])
    raise SystemExit(f"--policy: got {kind!r}, expected 'random' or 'noisy-linear'")


def run_episodes(env, policy, episodes: int, seed: int) -> dict:
    safe, fallbacks, modified, steps = 0, 0, 0, 0
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        ok = True
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs))
            steps += 1
            if "shield" in info:
                fallbacks += bool(info["shield"]["fallback"])
                modified += info["shield"]["modified"]
            if terminated or truncated:
                ok = info["safe"]
                break
        safe += ok
    p = wilson(safe, episodes)
    return {
        "safe": safe,
        "episodes": episodes,
        "safe_rate": p.rate,
        "ci95": [p.lo, p.hi],
        "steps": steps,
        "fallbacks": fallbacks,
        "modified_actions": modified,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--policy", default="random")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=200, help="learn(): sample points")
    ap.add_argument("--draws", type=int, default=20_000, help="learn(): draws per point")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    system = load_system("pendulum")
    t0 = time.perf_counter()
    learned = learn(system, points=args.points, draws=args.draws, seed=args.seed)
    fit_s = time.perf_counter() - t0
    print(learned)
    out = {
        "policy": args.policy,
        "episodes": args.episodes,
        "seed": args.seed,
        "learned": repr(learned),
        "learn_seconds": fit_s,
        "runs": {},
    }
    for name, shield in (("none", None), ("cbf", Shield(system)), ("ddscbf-gp", Shield(system, learned))):
        env = SystemEnv(system)
        if shield is not None:
            env = SafetyShield(env, shield)
        t0 = time.perf_counter()
        res = run_episodes(env, make_policy(args.policy, env, args.seed), args.episodes, args.seed)
        res["seconds"] = time.perf_counter() - t0
        out["runs"][name] = res
        print(
            f"{name:>10}: safe {res['safe']}/{res['episodes']} = {100 * res['safe_rate']:.1f}% "
            f"(95% CI {100 * res['ci95'][0]:.1f}–{100 * res['ci95'][1]:.1f}%), {res['modified_actions']} of "
            f"{res['steps']} actions changed, {res['fallbacks']} fallbacks, {res['seconds']:.1f}s"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
