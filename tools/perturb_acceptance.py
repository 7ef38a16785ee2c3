"""How many uniform-random PerturbAgent edits pass its checks, per steer bound, on a pool.

    python tools/perturb_acceptance.py [--pool highway] [--rounds 8] [--seed 0]

Each round picks one non-AV agent valid at t_now per scene of the 64-scene pool (pool seed 0)
and uniform-random parameters in [-1, 1]^6, and applies PerturbAgent with: the fixed 0.15 rad
bound (the old default), a fixed 0.02 rad bound, and the default speed-aware bound
(``max_lateral_accel`` 2 m/s^2). Prints the accepted share and the refusal reasons.
"""

from __future__ import annotations

import argparse
import math

import torch

from marl_edit.edits import perturb as P
from marl_edit.edits.base import Reason
from marl_edit.env import EnvConfig, load_pool


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pool", default="highway")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    pool = load_pool(EnvConfig(pool=args.pool, pool_size=64, pool_seed=0))
    sc, geom = pool.scenarios, pool.geometry
    B = sc.batch_size
    bounds = {
        "fixed 0.15 rad": P.PerturbConfig(max_lateral_accel=math.inf),
        "fixed 0.02 rad": P.PerturbConfig(max_steer_offset=0.02, max_lateral_accel=math.inf),
        "speed-aware 2 m/s^2 (default)": P.PerturbConfig(),
    }
    for name, cfg in bounds.items():
        gen = torch.Generator().manual_seed(args.seed)  # the same draws for every bound
        ok, why = 0, {}
        for _ in range(args.rounds):
            valid = sc.agent_valid[:, :, sc.t_now].clone()
            valid[:, 0] = False
            agent = torch.multinomial(valid.float() + 1e-9, 1, generator=gen)[:, 0]
            params = torch.rand(B, P.NUM_PARAMS, generator=gen) * 2 - 1
            res = P.apply(
                sc, agent, params, cfg, seed=torch.zeros(B, dtype=torch.long), geometry=geom
            )
            ok += int((res.reason == 0).sum())
            for r in res.reason[res.reason != 0].tolist():
                why[Reason(r).name] = why.get(Reason(r).name, 0) + 1
        n = B * args.rounds
        print(f"{args.pool}, {name}: accepted {ok}/{n} = {ok / n:.2f}; refused {why}")


if __name__ == "__main__":
    main()
