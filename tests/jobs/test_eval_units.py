"""Known answers for the units of ``marl-edit eval``: the worst-of-budget pick per base, the
ordering checks of the tables, and the feasibility filter of ``measure``. Small hand-built
inputs, each answer worked out by hand in the test."""

from __future__ import annotations

import pytest
import torch

from marl_edit.errors import InputError
from marl_edit.evaluation import comparison, measure, tables
from marl_edit.scenario import Scenario
from marl_edit.search import common
from marl_edit.sources.synthetic import AgentSpec, make_scenario

NAN, INF = float("nan"), float("inf")
F, T = False, True


def pick(fault, gap) -> list[int]:
    out = common.worst_of_budget(
        torch.tensor(fault, dtype=torch.bool), torch.tensor(gap, dtype=torch.float64)
    )
    assert out.dtype == torch.long and out.shape == (len(fault),)
    return out.tolist()


# ----------------------------------------------------------------------------- worst of budget
def test_the_first_at_fault_try_wins_over_later_faults_and_any_gap():
    # row 0: faults at tries 1 and 2 (try 2 with the smaller gap), try 3 the smallest gap: 1
    # row 1: the only fault is the last try, every other gap is smaller: 3
    fault = [[F, T, T, F], [F, F, F, T]]
    gap = [[-5.0, 3.0, 1.0, -9.0], [-1.0, -2.0, -3.0, 7.0]]
    assert pick(fault, gap) == [1, 3]


def test_without_a_fault_the_smallest_gap_wins_and_the_first_of_equal_ones():
    # 0.5 at tries 1 and 2: 1; a row of equal gaps: 0; negative gaps (overlap): the most, -3 at 1
    fault = [[F, F, F, F], [F, F, F, F], [F, F, F, F]]
    gap = [[2.0, 0.5, 0.5, 1.0], [0.5, 0.5, 0.5, 0.5], [-1.0, -3.0, -3.0, 0.0]]
    assert pick(fault, gap) == [1, 0, 1]


def test_an_inf_gap_no_neighbour_ranks_after_every_finite_gap():
    # inf: the AV never had a neighbour, no contact information; a finite gap beats it
    fault = [[F, F, F], [F, F, F], [F, T, F]]
    gap = [[INF, 4.0, INF], [INF, INF, INF], [INF, INF, -1.0]]
    assert pick(fault, gap) == [1, 0, 1]  # all inf: the first; a fault wins even at inf


def test_a_nan_gap_is_never_picked_over_a_number():
    """NaN (nothing measured) ranks after +inf. ``gap.argmin``, the rule this replaced, takes
    the NaN (torch's argmin propagates it): it picked try 1 of row 1, not try 0 (gap 0.5)."""
    fault = [[F, F, F], [F, F, F], [F, F, F], [F, F, F], [F, T, F]]
    gap = [[NAN, 2.0, NAN], [0.5, NAN, 1.0], [NAN, INF, NAN], [NAN, NAN, NAN], [-2.0, NAN, NAN]]
    # 2.0 at 1; 0.5 at 0; +inf at 1 over the NaNs; all NaN: the first; a fault at a NaN gap
    # is still the collision found: 1
    assert pick(fault, gap) == [1, 0, 1, 0, 1]
    assert torch.tensor(gap[1]).argmin().item() == 1  # what the old rule did with row 1


def test_one_base_and_one_try():
    assert pick([[F]], [[3.0]]) == [0] and pick([[T]], [[NAN]]) == [0]
    assert pick([[F]], [[INF]]) == [0] and pick([[F]], [[NAN]]) == [0]
    assert pick([[F, F, F]], [[3.0, 1.0, 2.0]]) == [1]  # B = 1
    assert pick([[F], [T], [F]], [[3.0], [1.0], [NAN]]) == [0, 0, 0]  # R = 1


def test_the_pick_refuses_mismatched_or_empty_inputs():
    with pytest.raises(InputError, match="fault must be"):
        common.worst_of_budget(torch.zeros(2, 0, dtype=torch.bool), torch.zeros(2, 0))
    with pytest.raises(InputError, match="fault must be"):
        common.worst_of_budget(torch.zeros(2, 3), torch.zeros(2, 3))  # not bool
    with pytest.raises(InputError, match="gap must be"):
        common.worst_of_budget(torch.zeros(2, 3, dtype=torch.bool), torch.zeros(2, 2))


def test_folding_the_pick_try_by_try_is_the_pick_over_all_tries():
    """STRIVE keeps its answer so far and folds each round in (try 0 = the answer so far, try 1
    = the round's); that fold gives the pick over all the tries at once."""
    fault = torch.tensor([[F, T, T, F], [F, F, F, T], [F, F, F, F], [F, F, F, F]])
    gap = torch.tensor(
        [
            [-5.0, 3.0, 1.0, -9.0],
            [-1.0, -2.0, -3.0, 7.0],
            [2.0, 0.5, 0.5, 1.0],
            [4.0, 4.0, 4.0, 9.0],
        ],
        dtype=torch.float64,
    )
    B, R = fault.shape
    kept = torch.zeros(B, dtype=torch.long)  # round 0 is always kept (every gap < +inf)
    best_hit, best_gap = fault[:, 0].clone(), gap[:, 0].clone()
    for r in range(1, R):
        pair = torch.stack([best_hit, fault[:, r]], 1), torch.stack([best_gap, gap[:, r]], 1)
        better = common.worst_of_budget(*pair) == 1
        kept[better], best_hit[better], best_gap[better] = r, fault[better, r], gap[better, r]
    assert kept.tolist() == common.worst_of_budget(fault, gap).tolist() == [1, 3, 1, 0]


# ----------------------------------------------------------------------------- ordering
def entry(at_fault, jsd=(0.125, 0.125, 0.25), l2=1.0) -> dict:
    """One method's ``overall`` entry: what the ordering checks read. The JSDs [bits] are
    binary fractions, so that their sums compare exactly (0.5 by default)."""
    return {
        "at_fault": at_fault,
        "jsd_speed": jsd[0],
        "jsd_accel": jsd[1],
        "jsd_jerk": jsd[2],
        "l2_il": l2,
    }


def test_the_editor_better_than_random_on_every_count():
    overall = {"editor": entry(0.5, (0.125, 0.125, 0.125), 1.0), "random": entry(0.25, l2=2.0)}
    assert tables.ordering(overall, ("editor", "random")) == {
        "editor": {
            "against": ["random"],
            "highest_at_fault": True,
            "lowest_jsd": True,  # 0.375 < 0.5 bits
            "lowest_l2": True,  # 1.0 < 2.0 m
        }
    }


def test_the_editor_worse_than_random_or_tied_is_not_ahead():
    worse = {"editor": entry(0.25, (0.25, 0.25, 0.25), 2.0), "random": entry(0.5)}
    tied = {"editor": entry(0.5), "random": entry(0.5)}  # ties are not "higher" / "lower"
    mixed = {"editor": entry(0.5, (0.5, 0.0, 0.0), 1.0), "random": entry(0.5, l2=0.5)}
    no = {"against": ["random"], "highest_at_fault": False, "lowest_jsd": False}
    assert tables.ordering(worse, ("editor", "random")) == {"editor": {**no, "lowest_l2": False}}
    assert tables.ordering(tied, ("editor", "random")) == {"editor": {**no, "lowest_l2": False}}
    # summed JSD 0.5 vs 0.5 (a tie, though the speed JSD alone is worse); L2 1.0 vs 0.5
    assert tables.ordering(mixed, ("editor", "random")) == {"editor": {**no, "lowest_l2": False}}


def test_none_rates_in_the_ordering():
    """A rival without a number loses to a lead with one (its at-fault rate counts as 0, its
    JSD and L2 are not compared); a lead without one is never ahead."""
    lead_none = {"editor": entry(None, (0.125, None, 0.125), None), "random": entry(0.0)}
    rival_none = {"editor": entry(0.125), "random": entry(None, (0.125, 0.125, None), None)}
    both_zero = {"editor": entry(0.0), "random": entry(None, l2=None)}
    assert tables.ordering(lead_none, ("editor", "random"))["editor"] == {
        "against": ["random"],
        "highest_at_fault": False,
        "lowest_jsd": False,
        "lowest_l2": False,
    }
    assert tables.ordering(rival_none, ("editor", "random"))["editor"] == {
        "against": ["random"],
        "highest_at_fault": True,  # 0.125 > 0 (None)
        "lowest_jsd": True,
        "lowest_l2": True,
    }
    # 0.0 is not above a rival's None (counted 0); its JSD ties 0.5 = 0.5
    assert tables.ordering(both_zero, ("editor", "random"))["editor"] == {
        "against": ["random"],
        "highest_at_fault": False,
        "lowest_jsd": False,
        "lowest_l2": True,
    }


def test_the_ordering_compares_like_with_like_among_the_methods_run():
    overall = {
        "editor": entry(0.6),
        "random": entry(0.1),
        comparison.AGENT_EDITOR: entry(0.4, (0.125, 0.125, 0.125), 0.5),
        comparison.AGENT_RANDOM: entry(0.2),
        "bo": entry(0.3, l2=0.25),
        "advsim": entry(0.1),
        "strive": entry(0.5, (0.25, 0.25, 0.25), 3.0),
    }
    agents = (comparison.AGENT_EDITOR, "bo", "strive")  # no random-agents, advsim: not compared
    assert tables.ordering(overall, agents) == {
        comparison.AGENT_EDITOR: {
            "against": ["bo", "strive"],
            "highest_at_fault": False,  # 0.4 > bo's 0.3, not STRIVE's 0.5
            "lowest_jsd": True,
            "lowest_l2": False,  # 0.5 < 3.0 (STRIVE) but not < 0.25 (bo)
        }
    }
    # the editor against random only (not the agent-only baselines, which score lower)
    every = ("editor", "random", comparison.AGENT_EDITOR, comparison.AGENT_RANDOM, "bo", "advsim")
    out = tables.ordering(overall, (*every, "strive"))
    assert list(out) == ["editor", comparison.AGENT_EDITOR]
    assert out["editor"] == {
        "against": ["random"],
        "highest_at_fault": True,
        "lowest_jsd": False,  # 0.5 = 0.5
        "lowest_l2": False,  # 1.0 = 1.0
    }
    assert out[comparison.AGENT_EDITOR]["against"] == [
        comparison.AGENT_RANDOM,
        "bo",
        "advsim",
        "strive",
    ]
    # a lead without a rival, or a rival without its lead: nothing to say
    assert tables.ordering(overall, ("editor",)) == {}
    assert tables.ordering(overall, ("random", "bo", "advsim")) == {}
    assert tables.ordering(overall, ("editor", "bo")) == {}  # bo is not random's like


def test_the_ablation_ordering_steps_in_the_config_order():
    overall = {"M0": entry(0.1), "M1": entry(0.2), "M2": entry(0.2), "M3": entry(0.4)}
    assert tables.ablation_ordering(overall, ("M0", "M1", "M2", "M3")) == {
        "steps": {"M0->M1": True, "M1->M2": False, "M2->M3": True},  # 0.2 = 0.2 does not help
        "each_step_helps": False,
    }
    assert tables.ablation_ordering(overall, ("M0", "M1", "M3")) == {
        "steps": {"M0->M1": True, "M1->M3": True},
        "each_step_helps": True,
    }
    assert tables.ablation_ordering(overall, ("M3", "M0")) == {  # the given order, not sorted
        "steps": {"M3->M0": False},
        "each_step_helps": False,
    }


def test_the_ablation_ordering_with_none_rates_and_fewer_than_two_rungs():
    overall = {"M0": entry(0.1), "M1": entry(None), "M2": entry(0.3)}
    assert tables.ablation_ordering(overall, ("M0", "M1", "M2")) == {
        "steps": {"M0->M1": False, "M1->M2": False},  # no number on either side of M1
        "each_step_helps": False,
    }
    assert tables.ablation_ordering(overall, ("M0",)) == {}
    assert tables.ablation_ordering(overall, ()) == {}


# ----------------------------------------------------------------------------- feasibility
LEAD_X = 40.0
"""The car ahead of the AV [m]: the AV at 20 m/s from x = 0 reaches it (35 m between the boxes)
after 1.75 s."""


def highway_scene(teleport: tuple[int, ...] = (), lead_speed: float = 0.0) -> Scenario:
    """The AV (lane 0, 20 m/s), a car ahead in its lane at ``LEAD_X`` (``lead_speed``) and two
    cars beside it at 20 m/s (lanes 1 and 2). The agents of ``teleport`` jump 30 m forward
    from step 25 on (a 300 m/s step: kinematically infeasible); 1 s of history, 3 s ahead."""
    sc = make_scenario(
        [
            AgentSpec(0.0, 0.0, speed=20.0),
            AgentSpec(LEAD_X, 0.0, speed=lead_speed),
            AgentSpec(0.0, 4.0, speed=20.0),
            AgentSpec(0.0, 8.0, speed=20.0),
        ],
        steps=41,
        t_now=10,
    )
    xy = sc.agent_xy.clone()
    for a in teleport:
        xy[:, a, 25:, 0] += 30.0
    return sc.replace(agent_xy=xy).validate()


@pytest.fixture(scope="module")
def il_model():
    from marl_edit.planners.imitation import default

    return default().model


def test_measure_counts_the_newly_infeasible_finals_apart_and_as_no_collision(il_model):
    """Five bases and their finals, the AV following its log (a real drive) into the car
    ahead in all but the last (whose car ahead drives off at 20 m/s):

    0. base feasible, final: car 2 teleports -> newly infeasible (its collision not counted)
    1. base and final feasible -> a collision
    2. base: car 2 teleports, final the same -> not newly infeasible: a collision
    3. base: car 2 teleports, final: cars 2 and 3 -> car 3 newly infeasible (per agent)
    4. base and final feasible, no collision

    infeasible 2 (rows 0, 3); collisions and at-fault collisions 2 (rows 1, 2), of 5."""
    from marl_edit.planners import LogFollowingPlanner
    from marl_edit.sim import rules
    from marl_edit.sim.rollout import rollout

    bases = Scenario.stack(
        [
            highway_scene(),
            highway_scene(),
            highway_scene((2,)),
            highway_scene((2,)),
            highway_scene(),
        ]
    )
    finals = Scenario.stack(
        [
            highway_scene((2,)),
            highway_scene(),
            highway_scene((2,)),
            highway_scene((2, 3)),
            highway_scene(lead_speed=20.0),
        ]
    )
    # the scenes are what they say: the teleports, and only they, break the kinematic rule
    bad = [[F, F, T, F], [F, F, F, F], [F, F, T, F], [F, F, T, T], [F, F, F, F]]
    assert rules.kinematic_infeasibility(finals).any.tolist() == bad
    assert rules.kinematic_infeasibility(bases).any[:, 2].tolist() == [F, F, T, T, F]
    drive = rollout(finals, LogFollowingPlanner())
    # front contact with car 1 after step 17 (1.8 s: the boxes 35 m apart at 20 m/s)
    assert drive.first_collision.tolist() == [17, 17, 17, 17, -1]
    assert drive.collided_at_fault.tolist() == [T, T, T, T, F]
    res = common.SearchResult(
        final=finals,
        logs=[],
        drive=drive,
        rollouts=torch.ones(5, dtype=torch.long),
        objective=common.closest_gap(drive, finals),
        best_so_far=drive.collided_at_fault[:, None],
    )
    c = measure.measure_cell(bases, res, il_model)
    assert (c["bases"], c["infeasible"], c["invalid"]) == (5, 2, 0)
    assert (c["collision_n"], c["at_fault_n"]) == (2, 2)
    assert c["collision_per_base"] == c["at_fault_per_base"] == [0, 1, 1, 0, 0]
    assert (c["collision"], c["at_fault"]) == (0.4, 0.4)
    # the budget curve is the search's own (it does not filter): 4 of 5 found a hit
    assert c["budget_curve"] == [pytest.approx(0.8)]
