"""``marl-edit eval``: configs/eval_ci.yaml end to end, resume, refusal, replayable suites."""

import json
from pathlib import Path

import pytest

from marl_edit.cli import main
from marl_edit.config import ConfigError
from marl_edit.jobs import evaluate

CI = str(Path(__file__).resolve().parents[2] / "configs" / "eval_ci.yaml")


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "ci"
    assert main(["eval", "--config", CI, f"out={out}", "--json"]) == 0
    return out


def _cells(out: Path) -> dict[str, dict]:
    return {f.stem: json.loads(f.read_text()) for f in sorted((out / "cells").glob("*.json"))}


def test_eval_ci_writes_every_file_and_every_cell_has_numbers(ci_run):
    cfg = evaluate.Config(**{k: v for k, v in _yaml(CI).items() if k != "out"})
    for f in ("table.json", "table.md", "bars.png", "budget.png", "histograms.png"):
        assert (ci_run / f).stat().st_size > 0, f
    cells = _cells(ci_run)
    assert len(cells) == len(cfg.sets) * len(cfg.planners) * len(cfg.methods) * len(cfg.seeds)
    assert {c["method"] for c in cells.values()} == set(cfg.methods)
    limit = cfg.n_bases * cfg.budget
    for name, c in cells.items():
        for k in ("at_fault", "collision", "violations", "l2_il_base"):
            assert isinstance(c[k], float) and c[k] == c[k], (name, k)
        # L2 of the edited vehicles: a number wherever some final changed a vehicle
        assert (c["l2_il"] is None) == (c["l2_il_rows"] == 0), name
        assert c["l2_il"] is None or (isinstance(c["l2_il"], float) and c["l2_il"] >= 0), name
        assert all(isinstance(v, float) for v in c["jsd"].values()), name
        assert 1 <= c["rollouts"] <= limit, name  # measured, within the budget
        if c["method"] in evaluate.EDITOR_METHODS:
            assert c["rollouts"] == limit  # one episode per rollout, budget episodes per base
        assert len(c["budget_curve"]) == cfg.budget
        assert c["budget_curve"] == sorted(c["budget_curve"])  # found-so-far never drops
        assert c["budget_curve"][-1] >= c["at_fault"] - 1e-9 or c["infeasible"] or c["invalid"]
    table = json.loads((ci_run / "table.json").read_text())
    md = (ci_run / "table.md").read_text()
    for m in cfg.methods:
        assert f"| {m} |" in md
        assert table["overall"][m]["rollouts"] is not None


def test_every_suite_collision_replays_exactly(ci_run, capsys):
    suites = sorted(p for p in (ci_run / "suites").iterdir() if any(p.iterdir()))
    cells = _cells(ci_run)
    assert sum(c["suite"] for c in cells.values()) == sum(len(list(p.iterdir())) for p in suites)
    for p in suites:
        capsys.readouterr()
        assert main(["replay", str(p), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["all_reproduced"] is True, p


def test_a_killed_evaluation_resumes_from_its_finished_cells(ci_run, tmp_path):
    import shutil

    out = tmp_path / "again"
    shutil.copytree(ci_run, out)
    before = _cells(out)
    victim = sorted(before)[0]
    (out / "cells" / f"{victim}.json").unlink()
    shutil.rmtree(out / "suites" / victim, ignore_errors=True)
    (out / "table.json").unlink()
    assert main(["eval", "--config", CI, f"out={out}", "--json"]) == 0
    table = json.loads((out / "table.json").read_text())
    assert table["resumed_cells"] == len(before) - 1
    after = _cells(out)
    assert set(after) == set(before)
    drop = ("wall_s",)
    assert {k: v for k, v in after[victim].items() if k not in drop} == {
        k: v for k, v in before[victim].items() if k not in drop
    }  # the rerun cell gives the same numbers (one seed, one result)


def test_cells_run_in_worker_processes_give_the_same_numbers(ci_run, tmp_path):
    out = tmp_path / "jobs"
    args = ["eval", "--config", CI, f"out={out}", "methods=[random,advsim]", "jobs=2", "--json"]
    assert main(args) == 0
    got, ref = _cells(out), _cells(ci_run)
    assert set(got) and set(got) <= set(ref)
    drop = ("wall_s",)
    for name, c in got.items():
        assert {k: v for k, v in c.items() if k not in drop} == {
            k: v for k, v in ref[name].items() if k not in drop
        }, name
    table = json.loads((out / "table.json").read_text())
    assert set(table["overall"]) >= {"random", "advsim"}


def test_a_cell_another_process_finished_meanwhile_is_read_not_rerun(ci_run, tmp_path):
    import shutil

    out = tmp_path / "shared"
    (out / "cells").mkdir(parents=True)
    cfg = evaluate.Config(**{**_yaml(CI), "out": str(out)})
    shared, fps = evaluate._fingerprints(cfg)
    key = ("highway", "idm", "random", 0)
    name = evaluate.cell_name(*key)
    shutil.copy(ci_run / "cells" / f"{name}.json", out / "cells" / f"{name}.json")
    got = evaluate._run_cell(evaluate._Context(cfg), key, out, shared, fps)
    assert got == _cells(ci_run)[name]  # the other process's cell, wall_s and all
    assert not (out / "suites").exists()  # nothing was searched


def test_a_folder_of_another_evaluation_is_refused_and_left_alone(ci_run, capsys):
    before = {f: f.read_bytes() for f in (ci_run / "cells").glob("*.json")}
    capsys.readouterr()
    assert main(["eval", "--config", CI, f"out={ci_run}", "budget=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another evaluation" in err[0]
    assert {f: f.read_bytes() for f in (ci_run / "cells").glob("*.json")} == before


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"methods": ("editor", "nope")}, "methods"),
        ({"methods": ("editor", "editor")}, "methods"),
        ({"ablation": ("M0",)}, "ablation"),
        ({"ablation": ("editor=x.pt",)}, "ablation"),
        ({"ablation": ("M0=x.pt",), "ablation_sets": ("merge",)}, "ablation_sets"),
        ({"ablation": ("M0=x.pt",), "ablation_sets": ()}, "ablation_sets"),
        ({"strive_il_proxy_sets": ("merge",)}, "strive_il_proxy_sets"),
        ({"budget": 0}, "budget"),
        ({"jobs": 0}, "jobs"),
        ({"seeds": ()}, "seeds"),
        ({"sets": ("nowhere",)}, "pool"),
        ({"planners": ("no_such_planner",)}, "planners"),
    ],
)
def test_bad_config_values_are_named(bad, field):
    with pytest.raises(ConfigError, match=field):
        evaluate.Config(**bad)


def _yaml(path: str) -> dict:
    import yaml

    d = yaml.safe_load(Path(path).read_text())
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def test_an_ablation_editor_runs_in_its_own_env_and_gets_its_table(tmp_path):
    out = tmp_path / "abl"
    args = ["eval", "--config", CI, f"out={out}", "methods=[editor]", "budget=1", "--json"]
    assert main(args) == 0
    first = _cells(out)
    assert main([*args, "ablation=[Mx=default]"]) == 0  # more methods: the editor's cells reused
    assert json.loads((out / "table.json").read_text())["resumed_cells"] == len(first)
    cells = _cells(out)
    assert {c["method"] for c in cells.values()} == {"editor", "Mx"}
    # the same checkpoint, the same seed, the same bases: the same numbers
    a, b = (next(c for c in cells.values() if c["method"] == m) for m in ("editor", "Mx"))
    assert (a["at_fault"], a["rollouts"], a["jsd"]) == (b["at_fault"], b["rollouts"], b["jsd"])
    md = (out / "ablation.md").read_text()
    assert "| Mx |" in md and "| editor |" in md
    (out / "ablation.md").unlink()
    no_json = [a for a in args if a != "--json"]  # the text report too
    assert main([*no_json, "methods=[]", "ablation=[Mx=default]"]) == 0  # the rungs alone
    assert "| Mx |" in (out / "ablation.md").read_text()


def test_a_folder_with_a_table_but_no_cells_is_left_alone(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "table.md").write_text("my own notes\n")
    assert main(["eval", "--config", CI, f"out={out}"]) == 2
    assert "without their cells" in capsys.readouterr().err
    assert (out / "table.md").read_text() == "my own notes\n" and not (out / "cells").exists()


def test_the_l2_counts_only_the_vehicles_a_method_changed():
    """edited_agents_l2: NaN for an unedited final; finite only in the row whose car moved (or
    was added); every_vehicle scores the bases' own traffic."""
    import torch

    from marl_edit.planners.imitation import default
    from marl_edit.scenario import Scenario
    from marl_edit.sources.synthetic import AgentSpec, make_scenario

    rows = [
        make_scenario(
            [AgentSpec(0.0, 4.0, speed=20.0), AgentSpec(40.0, 4.0, speed=18.0)],
            steps=61,
            t_now=10,
        )
        for _ in range(3)
    ]
    bases = Scenario.stack(rows)
    il = default().model
    same = evaluate.edited_agents_l2(il, bases, bases)
    assert torch.isnan(same).all()
    xy = bases.agent_xy.clone()
    xy[1, 1, 11:, 1] += 1.5
    one = evaluate.edited_agents_l2(il, bases, bases.replace(agent_xy=xy))
    assert torch.isnan(one[[0, 2]]).all() and torch.isfinite(one[1]) and one[1] > 0
    valid = bases.agent_valid.clone()
    valid[2, 1, 11:] = False  # a car that leaves: its validity changed, but it is gone after now
    gone = evaluate.edited_agents_l2(il, bases, bases.replace(agent_valid=valid))
    assert torch.isnan(gone[2])  # no valid step in the horizon to measure
    every = evaluate.edited_agents_l2(il, bases, bases, every_vehicle=True)
    assert torch.isfinite(every).all()


def test_a_strive_cell_of_another_proxy_is_refused(ci_run, tmp_path, capsys):
    """Each strive cell records its planner proxy; a config that asks for another one in that
    cell refuses the folder instead of mixing the two."""
    import shutil

    cfg = evaluate.Config(**{k: v for k, v in _yaml(CI).items() if k != "out"})
    assert (
        cfg.strive_proxy("highway", "il") == "il" and cfg.strive_proxy("highway", "idm") == "drive"
    )
    off = evaluate.Config(sets=("highway", "merge"), strive_il_proxy_sets=("merge",))
    assert off.strive_proxy("highway", "il") == "drive" and off.strive_proxy("merge", "il") == "il"
    out = tmp_path / "proxy"
    shutil.copytree(ci_run, out)
    cells = sorted((out / "cells").glob("*__strive__*.json"))
    assert cells and all(json.loads(f.read_text())["proxy"] == "drive" for f in cells)
    c = json.loads(cells[0].read_text())
    c["proxy"] = "il"
    cells[0].write_text(json.dumps(c))
    capsys.readouterr()
    assert main(["eval", "--config", CI, f"out={out}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "proxy" in err[0] and cells[0].name in err[0]
