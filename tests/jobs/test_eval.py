"""``marl-edit eval``: configs/eval_ci.yaml end to end, resume, refusal, replayable suites,
stale cells rerun, intervals over bases, AdvSim's generations, the agent-only rows."""

import dataclasses
import json
from pathlib import Path

import pytest

from marl_edit.cli import main
from marl_edit.config import ConfigError
from marl_edit.evaluation import cells as eval_cells
from marl_edit.evaluation import comparison, fingerprints, measure, tables
from marl_edit.jobs import evaluate
from marl_edit.report import eval as eval_report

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
        if c["method"] in comparison.EDITOR_METHODS:
            assert c["rollouts"] == limit  # one episode per rollout, budget episodes per base
        assert len(c["budget_curve"]) == cfg.budget
        assert c["budget_curve"] == sorted(c["budget_curve"])  # found-so-far never drops
        assert c["budget_curve"][-1] >= c["at_fault"] - 1e-9 or c["infeasible"] or c["invalid"]
    table = json.loads((ci_run / "table.json").read_text())
    assert (table["format"], table["version"]) == (evaluate.TABLE_FORMAT, 1)
    md = (ci_run / "table.md").read_text()
    for m in cfg.methods:
        assert f"| {m} |" in md
        assert table["overall"][m]["rollouts"] is not None
    assert "L2 to IL [m] (n finals)" in md and "Wilson interval over the bases" in md


def test_every_cell_counts_its_failures_per_base_and_what_they_hit(ci_run):
    """Counts match the rates and the per-base flags; the region hits and the finals holding a
    region are counted from the drives and finals; the tables sum the counts over the cells."""
    cells = _cells(ci_run)
    table = json.loads((ci_run / "table.json").read_text())
    for name, c in cells.items():
        B = c["bases"]
        for k in ("at_fault", "collision"):
            flags = c[f"{k}_per_base"]
            assert len(flags) == B and set(flags) <= {0, 1}, name
            assert sum(flags) == c[f"{k}_n"] and c[k] == c[f"{k}_n"] / B, name
            n_reg = c[f"{k}_region_n"]
            assert 0 <= n_reg <= c[f"{k}_n"], name
            assert c[f"{k}_region"] == (n_reg / c[f"{k}_n"] if c[f"{k}_n"] else None), name
        assert all(
            a <= b for a, b in zip(c["at_fault_per_base"], c["collision_per_base"], strict=True)
        )
        assert 0 <= c["region_finals_n"] <= B and c["region_finals"] == c["region_finals_n"] / B
        if c["method"] not in ("editor", "random"):  # no one else can place a region
            assert c["region_finals_n"] == 0 and c["at_fault_region_n"] == 0, name
    for b in table["blocks"].values():
        for m, r in b["methods"].items():
            group = [
                c
                for c in cells.values()
                if (c["set"], c["planner"], c["method"]) == (b["set"], b["planner"], m)
            ]
            assert r["l2_il_finals"] == sum(c["l2_il_rows"] for c in group)
            assert r["finals"] == sum(c["bases"] for c in group)
            assert r["region_finals_n"] == sum(c["region_finals_n"] for c in group)
            assert r["at_fault_region"]["k"] == sum(c["at_fault_region_n"] for c in group)
            assert r["at_fault_region"]["n"] == sum(c["at_fault_n"] for c in group)


def test_random_has_the_editors_operations_and_random_agents_no_undrivable(ci_run):
    cells = _cells(ci_run)
    ops = {c["method"]: c["ops"] for c in cells.values() if "ops" in c}
    assert ops["random"] == ops["editor"] and "UNDRIVABLE" in ops["editor"]
    assert ops["random-agents"] == [o for o in ops["editor"] if o != "UNDRIVABLE"]


KEEPS_SPEED = str(Path(__file__).resolve().parents[1] / "planners" / "plugins" / "constant.py")


def test_every_suite_collision_replays_exactly(tmp_path, capsys):
    """The cells' suites replay bit for bit. A planner that keeps its speed (it rear-ends what
    is slower ahead) makes collisions in a tiny run: the gated Undrivable edit and IDM's MOBIL
    around obstacles leave the IDM planner of the CI run without any."""
    out = tmp_path / "crash"
    args = [f"out={out}", f"planners=[{KEEPS_SPEED}:ConstantSpeed]", "methods=[editor,random]"]
    assert main(["eval", "--config", CI, *args, "n_bases=4", "--json"]) == 0
    capsys.readouterr()
    folder = out / "suites"
    suites = sorted(p for p in folder.iterdir() if any(p.iterdir())) if folder.is_dir() else []
    cells = _cells(out)
    assert sum(c["suite"] for c in cells.values()) == sum(len(list(p.iterdir())) for p in suites)
    assert suites, "the seeded run has collisions to replay"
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
    key = ("highway", "idm", "random", 0)
    ctx = comparison.Context(cfg)
    shared, deps = fingerprints.fingerprints(ctx, [key])
    name = eval_cells.cell_name(*key)
    shutil.copy(ci_run / "cells" / f"{name}.json", out / "cells" / f"{name}.json")
    got = eval_cells.run_cell(ctx, key, out, shared, deps[key])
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
        ({"methods": ("editor", "editor-agents")}, "methods"),
        ({"agent_editor_checkpoint": 3}, "agent_editor_checkpoint"),
        ({"agent_editor_checkpoint": " "}, "agent_editor_checkpoint"),
        ({"ablation": ("editor-agents=x.pt",)}, "ablation"),
        ({"budget": float("nan")}, "budget"),
        ({"n_bases": -1}, "n_bases"),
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
    assert "marl-edit did not make there (table.md)" in capsys.readouterr().err
    assert (out / "table.md").read_text() == "my own notes\n" and not (out / "cells").exists()
    assert sorted(p.name for p in out.iterdir()) == ["table.md"]  # no manifest either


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
    same = measure.edited_agents_l2(il, bases, bases)
    assert torch.isnan(same).all()
    xy = bases.agent_xy.clone()
    xy[1, 1, 11:, 1] += 1.5
    one = measure.edited_agents_l2(il, bases, bases.replace(agent_xy=xy))
    assert torch.isnan(one[[0, 2]]).all() and torch.isfinite(one[1]) and one[1] > 0
    valid = bases.agent_valid.clone()
    valid[2, 1, 11:] = False  # a car that leaves: its validity changed, but it is gone after now
    gone = measure.edited_agents_l2(il, bases, bases.replace(agent_valid=valid))
    assert torch.isnan(gone[2])  # no valid step in the horizon to measure
    every = measure.edited_agents_l2(il, bases, bases, every_vehicle=True)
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


def test_a_stale_cell_is_rerun_not_reused(ci_run, tmp_path, monkeypatch):
    """A cell's fingerprint covers the package source (and every other dependency): with
    another source digest the folder's cell is rerun and replaced, the change named."""
    import shutil

    out = tmp_path / "stale"
    shutil.copytree(ci_run, out)
    name = eval_cells.cell_name("highway", "idm", "random", 0)
    before = _cells(out)[name]
    assert before["depends"]["source"] == fingerprints.source_digest()
    monkeypatch.setattr(fingerprints, "source_digest", lambda: "another source")
    args = ["eval", "--config", CI, f"out={out}", "methods=[random]", "--json"]
    assert main(args) == 0
    table = json.loads((out / "table.json").read_text())
    assert table["resumed_cells"] == 0
    assert table["stale_cells"] == [{"cell": name, "changed": ["source"]}]
    after = _cells(out)[name]
    assert after["depends"]["source"] == "another source"
    assert after["fingerprint"] != before["fingerprint"]
    drop = ("wall_s", "fingerprint", "depends")  # the same code in fact: the same numbers
    assert {k: v for k, v in after.items() if k not in drop} == {
        k: v for k, v in before.items() if k not in drop
    }
    assert main(args) == 0  # now current: reused
    table = json.loads((out / "table.json").read_text())
    assert table["resumed_cells"] == 1 and table["stale_cells"] == []


def test_a_changed_plugin_planner_file_reruns_only_its_cells(tmp_path):
    """The planner's file is a dependency of its own cells only: the idm cell is reused, the
    plug-in's rerun; a config with more planners reuses the cells of one with fewer."""
    plug = tmp_path / "plug.py"
    plug.write_text(
        "from marl_edit.planners.idm import IDMPlanner\n\n\nclass Plug(IDMPlanner):\n    pass\n"
    )
    spec = f"{plug}:Plug"
    out = tmp_path / "plugin"
    args = ["eval", "--config", CI, f"out={out}", "methods=[random]", "budget=1", "--json"]
    assert main([*args, "planners=[idm]"]) == 0
    assert main([*args, f"planners=[idm, '{spec}']"]) == 0
    table = json.loads((out / "table.json").read_text())
    assert table["resumed_cells"] == 1 and table["stale_cells"] == []
    plug_cell = eval_cells.cell_name("highway", spec, "random", 0)
    first = _cells(out)[plug_cell]
    assert first["depends"]["planner"]["file"] is not None
    plug.write_text(plug.read_text() + "# retrained\n")
    assert main([*args, f"planners=[idm, '{spec}']"]) == 0
    table = json.loads((out / "table.json").read_text())
    assert table["resumed_cells"] == 1
    assert table["stale_cells"] == [{"cell": plug_cell, "changed": ["planner"]}]
    assert (
        _cells(out)[plug_cell]["depends"]["planner"]["file"] != first["depends"]["planner"]["file"]
    )


def test_the_paper_budget_gives_advsim_two_generations_and_the_table_says_so(ci_run, tmp_path):
    """At the paper's budget AdvSim's default population (8) bought one generation; the eval
    cuts it to 4 x 2. Each advsim cell records population and generations; table.md states
    them, and says so when a budget of 1 buys only one."""
    from marl_edit.search import advsim

    paper = _yaml(str(Path(CI).with_name("eval_paper.yaml")))
    default = advsim.AdvSimConfig().population
    assert advsim.split_budget(paper["budget"], default)[1] == 1  # before: one generation
    cfg = evaluate.Config(**{k: v for k, v in _yaml(CI).items() if k != "out"})
    _, config = comparison.baseline_config(
        dataclasses.replace(cfg, budget=paper["budget"]), "highway", "idm", "advsim"
    )
    assert advsim.split_budget(paper["budget"], config.population) == (4, 2)
    ci = [c for c in _cells(ci_run).values() if c["method"] == "advsim"]
    assert ci and all(c["generations"] >= 2 for c in ci)
    assert all(c["rollouts"] <= c["population"] * c["generations"] * c["bases"] for c in ci)
    assert "advsim: population 1 x 2 generations per base" in (ci_run / "table.md").read_text()
    assert "fewer than 2 generations" not in (ci_run / "table.md").read_text()
    out = tmp_path / "one"
    args = ["eval", "--config", CI, f"out={out}", "methods=[advsim]", "budget=1", "--json"]
    assert main(args) == 0
    (c,) = _cells(out).values()
    assert (c["population"], c["generations"]) == (1, 1)
    assert "fewer than 2 generations in some cells" in (out / "table.md").read_text()


def test_the_rate_intervals_are_over_bases_not_bases_times_seeds(ci_run):
    """Two seeds of the same 2 bases, 1 and 2 at-fault finals: pooled 3/4, the Wilson interval
    of 1.5 of 2 bases (not of 3 of 4 finals); the average pools the bases of both blocks."""
    from marl_edit.metrics import wilson_interval

    ref = _cells(ci_run)[eval_cells.cell_name("highway", "idm", "random", 0)]

    def cell(s, seed, flags):
        return {
            **ref,
            "set": s,
            "seed": seed,
            "at_fault_per_base": flags,
            "at_fault_n": sum(flags),
            "at_fault": sum(flags) / 2,
            "collision_per_base": flags,
            "collision_n": sum(flags),
            "collision": sum(flags) / 2,
            "collision_region_n": 0,
            "at_fault_region_n": 0,
        }

    cells = [
        cell("highway", 0, [1, 0]),
        cell("highway", 1, [1, 1]),
        cell("merge", 0, [0, 0]),
        cell("merge", 1, [0, 0]),
    ]
    cfg = evaluate.Config(
        methods=("random",), planners=("idm",), sets=("highway", "merge"), n_bases=2, seeds=(0, 1)
    )
    base = dict.fromkeys(
        ("highway|idm", "merge|idm"),
        {"at_fault_rate": 0.0, "at_fault": 0, "valid": 2, "collision_rate": 0.0},
    )
    t = tables.tables(cfg, cells, base)
    r = t["blocks"]["highway|idm"]["methods"]["random"]
    assert r["at_fault"]["pooled"] == 0.75 and (r["bases"], r["finals"]) == (2, 4)
    want = [round(x, 6) for x in wilson_interval(1.5, 2)]
    assert r["at_fault_ci"] == want != [round(x, 6) for x in wilson_interval(3, 4)]
    o = t["overall"]["random"]
    assert o["at_fault"] == 0.375 and o["bases"] == 4
    assert o["at_fault_ci"] == [round(x, 6) for x in wilson_interval(1.5, 4)]
    assert "over the bases" in t["intervals"]
    md = eval_report.markdown(t, ("random",))
    lo, hi = (x * 100 for x in want)
    assert (
        f"| random | 75.0 [{lo:.1f}, {hi:.1f}] |" in md and "Wilson interval over the bases" in md
    )


def _agent_only_checkpoint(path: Path) -> Path:
    """A stand-in agent-only editor: the shipped checkpoint with Undrivable switched off in its
    env config (the actor's meta head is masked by the env's operations; no training)."""
    import torch

    from marl_edit.models import editor_weights
    from marl_edit.search.editors import SHIPPED_EDITOR

    ck = editor_weights.load(SHIPPED_EDITOR)
    ck["env"]["edits"]["enabled"] = [0, 1, 2, 4]  # Perturb, AddAgent, Reconfigure, Terminate
    torch.save(ck, path)
    return path


def test_the_agent_only_rows_run_like_for_like(tmp_path, capsys):
    """editor-agents runs from agent_editor_checkpoint in its own env config (no Undrivable);
    random-agents then takes exactly its operations and env config; the ordering compares
    editor-agents with the agent-only methods and the editor with random."""
    ck = _agent_only_checkpoint(tmp_path / "agents.pt")
    out = tmp_path / "agents"
    args = [
        "eval",
        "--config",
        CI,
        f"out={out}",
        "methods=[editor, random, random-agents]",
        "budget=1",
        "--json",
    ]
    assert main(args) == 0  # without the checkpoint: random-agents in the editor's env
    alone = _cells(out)[eval_cells.cell_name("highway", "idm", "random-agents", 0)]
    assert main([*args, f"agent_editor_checkpoint={ck}"]) == 0
    table = json.loads((out / "table.json").read_text())
    cells = {c["method"]: c for c in _cells(out).values()}
    assert set(cells) == {"editor", "random", "random-agents", "editor-agents"}
    ea, ra = cells["editor-agents"], cells["random-agents"]
    assert ea["ops"] == ra["ops"] == ["PERTURB", "ADD", "RECONFIGURE", "TERMINATE"]
    assert ea["depends"]["method"]["env"] == ra["depends"]["method"]["env"]
    assert ea["region_finals_n"] == 0 and ra["region_finals_n"] == 0
    assert ea["rollouts"] == ea["bases"] * 1
    # the stand-in's env config is the editor's with Undrivable off, which is what
    # random-agents ran in before: its cell is reused with the editor's and random's
    assert alone["depends"]["method"]["env"] == ra["depends"]["method"]["env"]
    assert table["resumed_cells"] == 3 and table["stale_cells"] == []
    o = table["ordering"]
    assert o["editor"]["against"] == ["random"]
    assert o["editor-agents"]["against"] == ["random-agents"]
    md = (out / "table.md").read_text()
    assert "| editor-agents |" in md and "- editor-agents vs random-agents (agent edits only)" in md
    assert md.index("| editor-agents |") < md.index("| random-agents |")
    # an editor that places regions is not an agent-only editor: one error naming the field
    from marl_edit.search.editors import SHIPPED_EDITOR

    capsys.readouterr()
    bad = [
        "eval",
        "--config",
        CI,
        f"out={tmp_path / 'bad'}",
        f"agent_editor_checkpoint={SHIPPED_EDITOR}",
    ]
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "agent_editor_checkpoint" in err[0] and "UNDRIVABLE" in err[0]
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    bad[-1] = f"agent_editor_checkpoint={junk}"
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "agent_editor_checkpoint" in err[0] and "junk.pt" in err[0]
    bad[-1] = f"agent_editor_checkpoint={tmp_path / 'no' / 'such.pt'}"
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "agent_editor_checkpoint" in err[0] and "such.pt" in err[0]
    assert not (tmp_path / "bad").exists()  # refused before any output
    # a config file naming a missing checkpoint that an override replaces runs
    assert evaluate.Config(agent_editor_checkpoint="no/such/editor.pt").agent_editor_checkpoint


def test_measure_counts_the_failures_that_hit_a_region():
    """measure(): the at-fault and all-collision counts, per-base flags, the finals holding a
    region and the failures whose first hit is one (collided_with < 0), from the drive."""
    import dataclasses as dc

    import torch

    from marl_edit.env import EnvConfig, load_pool
    from marl_edit.planners import IDMPlanner
    from marl_edit.planners.imitation import default
    from marl_edit.search.common import SearchResult, drive

    env = EnvConfig(pool="highway", pool_size=4, pool_seed=1000)
    pool = load_pool(env)
    bases, _ = pool.rows(torch.arange(4))
    out = drive(bases, IDMPlanner(), env.traffic_mode)
    box = bases.region_box.clone()
    valid = bases.region_valid.clone()
    valid[:, 0] = torch.tensor([True, True, False, False])
    box[:2, 0] = bases.agent_xy.new_tensor([500.0, 500.0, 0.0, 4.8, 1.9])  # far off the road
    final = bases.replace(region_box=box, region_valid=valid)
    hit = dc.replace(
        out,
        first_collision=torch.tensor([3, 5, 7, -1]),
        collided_with=torch.tensor([-1, 2, -2, 0]),  # region 0, agent 2, region 1, none
        at_fault=torch.tensor([True, True, False, False]),
    )
    res = SearchResult(
        final=final,
        logs=[],
        drive=hit,
        rollouts=torch.ones(4, dtype=torch.long),
        objective=torch.zeros(4, dtype=torch.float64),
        best_so_far=torch.zeros(4, 1, dtype=torch.bool),
    )
    c = measure.measure_cell(bases, res, default().model)
    assert c["infeasible"] == 0
    assert (c["at_fault_n"], c["collision_n"]) == (2, 3)
    assert c["at_fault_per_base"] == [1, 1, 0, 0] and c["collision_per_base"] == [1, 1, 1, 0]
    assert (c["region_finals_n"], c["region_finals"]) == (2, 0.5)
    assert (c["at_fault_region_n"], c["at_fault_region"]) == (1, 0.5)
    assert (c["collision_region_n"], c["collision_region"]) == (2, 2 / 3)


def test_a_damaged_cell_is_refused_by_name(ci_run, tmp_path):
    """A cell file missing a field the tables read is one line naming the file and the field
    (not a KeyError from inside the tables); nothing is overwritten."""
    import shutil

    out = tmp_path / "damaged"
    shutil.copytree(ci_run, out)
    victim = sorted((out / "cells").glob("*.json"))[0]
    cell = json.loads(victim.read_text())
    del cell["at_fault_n"]
    victim.write_text(json.dumps(cell))
    with pytest.raises(ConfigError, match=rf"{victim.name}: field 'at_fault_n' is missing"):
        evaluate.run(evaluate.Config(**{**_yaml(CI), "out": str(out)}))
    assert json.loads(victim.read_text()) == cell  # left as it was


def test_every_cell_counts_its_failures_by_mode_and_the_table_sums_them(ci_run):
    """Each cell classifies its finals' collisions (``sim.modes``): the modes' failures
    sum to its collision count and their at-fault counts to its at-fault count; the table sums
    them per method over seeds and blocks, and table.md shows them beside the plain rates."""
    from marl_edit.analysis import Mode

    cells = _cells(ci_run)
    for name, c in cells.items():
        modes = c["modes"]
        assert all(Mode.of_label(k) is not Mode.NONE for k in modes), name
        assert sum(v["failures"] for v in modes.values()) == c["collision_n"], name
        assert sum(v["at_fault"] for v in modes.values()) == c["at_fault_n"], name
    table = json.loads((ci_run / "table.json").read_text())
    for m, o in table["overall"].items():
        mine = [c for c in cells.values() if c["method"] == m]
        assert sum(v["failures"] for v in o["modes"].values()) == sum(
            c["collision_n"] for c in mine
        )
    if any(c["modes"] for c in cells.values()):
        assert "## Failures by mode" in (ci_run / "table.md").read_text()
