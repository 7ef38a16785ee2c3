"""How many uniform-random Undrivable edits pass its gates, and which gate refuses the others.

    python tools/undrivable_acceptance.py [--pool highway] [--rounds 8] [--seed 0]

Each round draws uniform-random parameters in [-1, 1]^3 for every scene of the 64-scene pool
(pool seed 0, one region slot free per scene) and applies Undrivable with: the defaults as the
editing env resolves them for the pool's traffic (replay for highway-env pools, so other cars'
logged futures count; replay-IDM for real data), the same with traffic reacting to regions
(only histories count), and the old single stopping-distance check (straight ahead, no
reaction time; the other gates off) for comparison. Prints the accepted share and the
refusal reasons (the first failing gate of each row).
"""

from __future__ import annotations

import argparse
import math

import torch

from marl_edit.edits import undrivable as U
from marl_edit.edits.base import Reason
from marl_edit.env import EnvConfig, load_pool

OLD = U.UndrivableConfig(
    max_ahead=60.0,
    max_lat=4.0,
    max_heading=0.3,
    av_reaction_time=0.0,
    max_heading_error=math.pi / 2,  # modulo pi: never misaligned
    lane_centre_tolerance=100.0,  # every centre is in some lane
    max_regions_per_scene=100,
    reacting_traffic=True,
)
"""As before the gates (what ``max_regions`` slots allow, straight stopping path only); its
histories still count (a gate the old code lacked, kept so the rows stay comparable)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pool", default="highway")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    env = EnvConfig(pool=args.pool, pool_size=64, pool_seed=0)
    pool = load_pool(env)
    sc, geom = pool.scenarios, pool.geometry
    B = sc.batch_size
    configs = {
        f"default ({env.traffic_mode.value} traffic)": env.edits.undrivable,
        "traffic reacting to regions": U.UndrivableConfig(reacting_traffic=True),
        "old ranges, straight stopping check (histories still count)": OLD,
    }
    for name, cfg in configs.items():
        gen = torch.Generator().manual_seed(args.seed)  # the same draws for every config
        ok, why = 0, {}
        for _ in range(args.rounds):
            params = torch.rand(B, U.NUM_PARAMS, generator=gen) * 2 - 1
            zeros = torch.zeros(B, dtype=torch.long)
            res = U.apply(sc, zeros, params, cfg, seed=zeros, geometry=geom)
            ok += int((res.reason == 0).sum())
            for r in res.reason[res.reason != 0].tolist():
                why[Reason(r).name] = why.get(Reason(r).name, 0) + 1
        n = B * args.rounds
        why = dict(sorted(why.items(), key=lambda kv: -kv[1]))
        print(f"{args.pool}, {name}: accepted {ok}/{n} = {ok / n:.2f}; refused {why}")


if __name__ == "__main__":
    main()
