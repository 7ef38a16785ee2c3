"""marl-edit stress: the shipped editor on a few episodes: the report's fields and ranges, a
suite that replays exactly, the same numbers for the same seed, no overwriting, a failing
plug-in planner counted as invalid episodes, a partial report on Ctrl-C.

The runs that need failures drive a plug-in planner that speeds up and never steers
(``plugins/speeding.py``): the IDM planner, which now pulls out around parked cars as
highway-env's IDMVehicle does, seldom fails in a few episodes against the gated editor."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main

PLUGINS = Path(__file__).resolve().parents[1] / "planners" / "plugins"
PNG = b"\x89PNG\r\n\x1a\n"
SPEEDING = f"{PLUGINS / 'speeding.py'}:Speeding"


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/jobs/conftest.py


def stress(out, *extra, analyze: bool = False):
    """The stress command line; the failure analysis only where a test reads it (it costs
    about 10 batched rollouts a run)."""
    return ["stress", "--out", str(out), "--quiet", "--json", *extra] + (
        [] if analyze or "--no-analyze" in extra else ["--no-analyze"]
    )


def numbers(s: dict) -> dict:
    """The report without its wall times and the run's own paths."""
    return {k: v for k, v in s.items() if k not in ("seconds", "config", "out")}


def check_rates(r: dict, drives: int) -> None:
    assert r["drives"] == drives and r["valid"] + r["invalid"] == drives
    for key in ("collision", "at_fault"):
        rate, (lo, hi) = r[f"{key}_rate"], r[f"{key}_ci95"]
        assert 0.0 <= lo <= rate <= hi <= 1.0
    assert r["at_fault"] <= r["collisions"] <= r["valid"]


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress") / "a"
    argv = stress(out, "--episodes", "6", "--num-envs", "6", "--planner", SPEEDING, analyze=True)
    assert main(argv) == 0
    return out


def test_report_fields_ranges_and_files(run_a):
    s = json.loads((run_a / "report.json").read_text())
    assert s["episodes"] == s["episodes_requested"] == 6 and s["interrupted"] is False
    assert (s["format"], s["version"]) == ("marl-edit stress report", 2)
    assert s["planner"] == SPEEDING and s["pool"] == "highway" and s["traffic"] == "replay"
    check_rates(s["stressed"], 6)
    check_rates(s["base"], s["pool_size"])
    check_rates(s["base_drawn"], 6)
    assert s["invalid_episodes"] == 0
    assert s["planner_rollouts"]["base"] == s["pool_size"]
    assert s["planner_rollouts"]["stressed"] >= 6
    fails = [e for e in s["episode_rows"] if e["collided"]]
    assert s["suite_scenarios"] == len(fails) == s["stressed"]["collisions"]
    assert sum(s["contacts"]["stressed"].values()) == len(fails)
    assert fails  # the speeding planner collides in this seeded run
    # keep_solvable: no edit may leave the AV without a safe anchor, so every failure found
    # on a base that had one keeps one (a solvable share of 1)
    assert all(e["n_safe_after"] > 0 for e in fails if e["n_safe_before"] > 0)
    if all(e["n_safe_before"] > 0 for e in fails):
        assert s["solvable_share"] == 1.0
    assert 0.0 <= s["solvable_share"] <= 1.0
    ttc = s["time_to_collision_s"]
    assert 0.0 < min(e["time_to_collision_s"] for e in fails) <= ttc["mean"]
    assert 0.0 < ttc["median"] <= max(e["time_to_collision_s"] for e in fails)
    w = s["worst"][0]
    assert (run_a / w["suite"] / "scenario.json").is_file()
    assert (run_a / w["recording"]).is_file()  # collisions are recorded by default
    for q in ("speed", "accel", "jerk"):
        assert 0.0 <= s["realism"]["jsd"][q] <= 1.0
    for key in ("base", "stressed"):
        assert 0.0 <= s["realism"]["rule_violations"][key]["any"] <= 1.0
    edits = sum(e["edits"] for e in s["episode_rows"])
    assert sum(v["chosen"] for v in s["operations"].values()) == edits
    assert all(v["accepted"] <= v["chosen"] for v in s["operations"].values())
    assert (run_a / "report.md").read_text().startswith("# marl-edit stress")
    assert (run_a / "summary.png").read_bytes()[:8] == PNG


def test_suite_replays_exactly(run_a, capsys):
    assert any((run_a / "suite").iterdir())  # the seeded tiny run has collisions
    capsys.readouterr()
    assert main(["replay", str(run_a), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["all_reproduced"] is True and r["logs_replay"] == r["logs_checked"] == r["scenarios"]


def test_same_seed_same_numbers_and_no_overwrite(run_a, tmp_path, capsys):
    assert (
        main(
            stress(
                tmp_path / "b",
                "--episodes",
                "6",
                "--num-envs",
                "6",
                "--planner",
                SPEEDING,
                analyze=True,
            )
        )
        == 0
    )
    a = json.loads((run_a / "report.json").read_text())
    b = json.loads((tmp_path / "b" / "report.json").read_text())
    assert numbers(a) == numbers(b)
    capsys.readouterr()
    before = (run_a / "report.json").read_bytes()
    assert main(stress(run_a, "--episodes", "6")) == 2
    assert "exists already" in capsys.readouterr().err
    assert (run_a / "report.json").read_bytes() == before


def test_a_nan_plugin_planner_invalidates_its_rows_only(tmp_path, capsys):
    spec = f"{PLUGINS / 'nan_rows.py'}:NaNRows"  # NaN on odd rows of each batch
    argv = stress(tmp_path / "n", "--planner", spec, "--episodes", "4", "--num-envs", "4")
    assert main([*argv, "recording.mode=off"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["base"]["invalid"] == s["pool_size"] // 2  # one batch of 64: the 32 odd rows
    assert s["base"]["valid"] == s["pool_size"] // 2 and s["stressed"]["drives"] == 4
    assert s["invalid_episodes"] == s["stressed"]["invalid"] == 4 - s["stressed"]["valid"]
    assert all(e["suite"] is None for e in s["episode_rows"] if e["invalid"])


def test_a_failing_plugin_planner_gives_invalid_episodes_not_a_crash(tmp_path, capsys):
    spec = f"{PLUGINS / 'wrong_shape.py'}:WrongShape"
    out = tmp_path / "w"
    argv = stress(out, "--planner", spec, "--episodes", "3", "--num-envs", "3")
    assert main([*argv, "recording.mode=off"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["planner"] == spec and s["invalid_episodes"] == 3
    assert s["stressed"]["invalid"] == 3 and s["stressed"]["collision_rate"] is None
    assert s["base"]["invalid"] == s["base"]["drives"] == s["pool_size"]
    assert s["suite_scenarios"] == 0 and not any((out / "suite").iterdir())
    assert "n/a" in (out / "report.md").read_text()


def test_ctrl_c_leaves_a_valid_partial_report(tmp_path, monkeypatch, capsys):
    from marl_edit.env import EditorVecEnv

    step = EditorVecEnv.step
    calls = []

    def interrupted_step(self, actions):
        calls.append(1)
        if len(calls) == 8:  # two envs: after about 2 finished episodes
            raise KeyboardInterrupt
        return step(self, actions)

    monkeypatch.setattr(EditorVecEnv, "step", interrupted_step)
    out = tmp_path / "i"
    assert main(stress(out, "--episodes", "20", "--num-envs", "2")) == 130
    s = json.loads((out / "report.json").read_text())
    assert s["interrupted"] is True and 1 <= s["episodes"] < 20
    assert len(s["episode_rows"]) == s["episodes"]
    assert "INTERRUPTED" in (out / "report.md").read_text()
    folders = list((out / "suite").iterdir())
    assert len(folders) == s["suite_scenarios"]
    assert all((f / "scenario.json").is_file() and not f.name.startswith(".") for f in folders)
    monkeypatch.setattr(EditorVecEnv, "step", step)
    if folders:
        capsys.readouterr()
        assert main(["replay", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["all_reproduced"] is True


def scale_free(s: dict) -> dict:
    """The numbers of a report, without what says where and how it ran."""
    return {k: v for k, v in numbers(s).items() if k != "scale_out"}


@pytest.fixture(scope="module")
def run_chunks(tmp_path_factory):
    """12 episodes in 3 chunks of 4, in this process."""
    out = tmp_path_factory.mktemp("stress") / "c"
    assert main(stress(out, "--episodes", "12", "--num-envs", "4", "--planner", SPEEDING)) == 0
    return out


def test_two_worker_processes_give_the_one_process_report(run_chunks, tmp_path):
    out = tmp_path / "w2"
    argv = stress(out, "--episodes", "12", "--num-envs", "4", "--workers", "2")
    assert main([*argv, "--planner", SPEEDING]) == 0
    a = json.loads((run_chunks / "report.json").read_text())
    b = json.loads((out / "report.json").read_text())
    assert b["scale_out"] == {"workers": 2, "ray": None, "chunks": 3}
    assert scale_free(a) == scale_free(b)
    assert a["planner_rollouts"]["stressed"] == 12  # one drive per episode, none wasted
    names = sorted(p.name for p in (run_chunks / "suite").iterdir())
    assert names == sorted(p.name for p in (out / "suite").iterdir()) and names
    from safetensors.torch import load_file

    for n in names:
        a_dir, b_dir = run_chunks / "suite" / n, out / "suite" / n
        assert (a_dir / "edit_log.json").read_bytes() == (b_dir / "edit_log.json").read_bytes()
        ta = load_file(a_dir / "final.scn.safetensors")  # (the header's key order may differ)
        tb = load_file(b_dir / "final.scn.safetensors")
        assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)
    assert sorted(p.name for p in (out / "recordings").iterdir()) == sorted(
        p.name for p in (run_chunks / "recordings").iterdir()
    )


@pytest.mark.slow  # a local ray cluster takes 1.5-4.5 min to start on 2 cores; the worker
# processes of test_two_worker_processes_give_the_one_process_report run in CI
def test_a_two_worker_local_ray_gives_the_one_process_report(run_chunks, tmp_path, capsys):
    pytest.importorskip("ray", reason="the marl-edit[ray] extra is not installed")
    out = tmp_path / "ray"
    argv = stress(out, "--episodes", "12", "--num-envs", "4", "--workers", "2", "--ray", "local")
    argv += ["--planner", SPEEDING]
    assert main(argv) == 0
    a = json.loads((run_chunks / "report.json").read_text())
    b = json.loads((out / "report.json").read_text())
    assert b["scale_out"] == {"workers": 2, "ray": "local", "chunks": 3}
    assert scale_free(a) == scale_free(b)
    capsys.readouterr()
    assert main(["replay", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["all_reproduced"] is True


def test_without_the_ray_extra_ray_is_one_line(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    out = tmp_path / "r"
    assert main(stress(out, "--episodes", "2", "--ray", "local")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "marl-edit[ray]" in err[0]
    assert not (out / "report.json").exists()


def test_a_ray_address_where_nothing_listens_is_one_line_in_seconds(tmp_path, capsys):
    import socket
    import time

    pytest.importorskip("ray", reason="the marl-edit[ray] extra is not installed")
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "r"
    t0 = time.monotonic()
    assert main(stress(out, "--episodes", "2", "--ray", f"127.0.0.1:{port}")) == 2
    assert time.monotonic() - t0 < 30  # ray.init alone retries for a minute or more
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"127.0.0.1:{port}" in err[0] and "cannot start or join" in err[0]
    assert not out.exists()


def test_a_budget_caps_the_planner_rollouts(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(stress(out, "--episodes", "50", "--num-envs", "4", "--budget", "70")) == 0
    s = json.loads(capsys.readouterr().out)
    pr = s["planner_rollouts"]
    assert pr["base"] == s["pool_size"] == 64 and pr["budget"] == 70
    assert s["episodes"] == s["episodes_planned"] == 6 and pr["total"] == 70
    assert main(stress(tmp_path / "b2", "--budget", "10")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "budget" in err[0] and "base 64" in err[0]


def test_the_random_editor_baseline_runs_in_the_same_env(tmp_path, capsys):
    out = tmp_path / "rand"
    assert main(stress(out, "--episodes", "8", "--num-envs", "4", "--checkpoint", "random")) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["editor"] == "random" and s["trained_iterations"] is None and s["episodes"] == 8
    assert s["pool"] == "highway" and s["planner_rollouts"]["stressed"] == 8
    assert "uniform-random" in (out / "report.md").read_text()
    assert main(stress(tmp_path / "r2", "--checkpoint", "random", "--finetune", "2")) == 2
    assert "random editor" in capsys.readouterr().err


def test_finetune_trains_on_this_planner_and_counts_its_rollouts(tmp_path, capsys):
    out = tmp_path / "ft"
    argv = stress(out, "--episodes", "4", "--num-envs", "4", "--finetune", "1")
    assert main([*argv, "--finetune-envs", "4"]) == 0
    s = json.loads(capsys.readouterr().out)
    ft = s["finetune"]
    assert ft["iterations"] == 1 and (out / ft["editor"]).is_file()
    ck = torch.load(out / ft["editor"], weights_only=True)
    assert ck["iteration"] == 0 and ck["planner"] == "idm"
    assert s["planner_rollouts"]["finetune"] == ft["last"]["episodes"] > 0
    assert s["planner_rollouts"]["total"] == 64 + s["planner_rollouts"]["finetune"] + 4
    if s["suite_scenarios"]:
        assert main(["replay", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["all_reproduced"] is True


def test_another_pool_seed_and_size_give_held_out_bases_that_replay(tmp_path, capsys):
    out = tmp_path / "p"
    argv = stress(out, "--episodes", "4", "--num-envs", "4", "--pool-size", "8")
    assert main([*argv, "--pool-seed", "1000"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["pool_size"] == 8 and s["base"]["drives"] == 8
    assert all(e["base_id"].startswith("highway-env:highway:seed=1000") for e in s["episode_rows"])
    for f in (out / "suite").iterdir():
        env = json.loads((f / "scenario.json").read_text())["env_config"]
        assert env["pool_seed"] == 1000 and env["pool_size"] == 8
    if s["suite_scenarios"]:
        assert main(["replay", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["all_reproduced"] is True


@pytest.fixture(scope="module")
def run_constant(tmp_path_factory):
    """32 episodes (one chunk) against a planner that keeps its speed and lane: in this seeded
    run it hits an unedited car (side, not at fault) and a region an edit parked (front, at
    fault). The IDM planner pulls out around parked cars: 6 or 12 IDM episodes have none."""
    out = tmp_path_factory.mktemp("stress") / "constant"
    spec = f"{PLUGINS / 'constant.py'}:ConstantSpeed"
    argv = stress(out, "--planner", spec, "--episodes", "32", "--num-envs", "32")
    assert main([*argv, "recording.mode=off"]) == 0
    return out


def test_failure_breakdown_agrees_with_the_rows_and_the_suite(run_constant):
    from collections import Counter

    from safetensors.torch import load_file

    from marl_edit.evaluation.measure import EDIT_OPS, HIT_KINDS

    s = json.loads((run_constant / "report.json").read_text())
    rows, f = s["episode_rows"], s["failures"]
    fails = [e for e in rows if e["collided"] and not e["invalid"]]
    assert fails  # this seeded run has failures (fixture)
    assert all(e["hit_kind"] is None and e["hit_ops"] is None for e in rows if e not in fails)
    assert all(e["hit_kind"] in HIT_KINDS for e in fails)
    assert f["all"]["episodes"] == len(fails) == s["stressed"]["collisions"]
    assert f["at_fault"]["episodes"] == s["stressed"]["at_fault"]
    for key, eps in (("all", fails), ("at_fault", [e for e in fails if e["at_fault"]])):
        b = f[key]
        assert b["episodes"] == len(eps) == sum(b["hit"].values())
        assert b["hit"]["region"] == sum(e["collided_with"] < 0 for e in eps)
        assert b["hit"]["edited_car"] + b["hit"]["unedited_car"] == sum(
            e["collided_with"] > 0 for e in eps
        )
        for kind, n in b["hit"].items():
            assert sum(b["hit_x_contact"][kind].values()) == n
        per_contact = Counter(e["contact"] for e in eps)
        for c in b["hit_x_contact"]["region"]:
            assert sum(b["hit_x_contact"][k][c] for k in b["hit"]) == per_contact[c]
        bases = Counter(e["base_id"] for e in eps)
        assert b["bases"]["distinct"] == len(bases) <= len(eps)
        assert b["bases"]["max_failures_per_base"] == max(bases.values(), default=0)
        assert bases[b["bases"]["max_base_id"]] == b["bases"]["max_failures_per_base"]
        for op in EDIT_OPS:
            assert b["operations"][op]["accepted"] == sum(e["ops_accepted"][op] for e in eps)
            assert b["operations"][op]["episodes"] == sum(e["ops_accepted"][op] > 0 for e in eps)
    cross = f["all"]["hit_x_contact"]
    for c, n in s["contacts"]["stressed"].items():  # the contact table, split by what was hit
        assert sum(cross[k][c] for k in cross) == n
    # the suite's edit logs (written apart from the rows) give the same operation counts
    by_episode = {e["episode"]: e for e in fails}
    folders = sorted((run_constant / "suite").iterdir())
    assert len(folders) == len(fails)
    accepted, using = Counter(), Counter()
    for d in folders:
        e = by_episode[json.loads((d / "scenario.json").read_text())["episode"]]
        edits = json.loads((d / "edit_log.json").read_text())["edits"]
        done = [r for r in edits if r["accepted"] and r["op_name"] != "TERMINATE"]
        ops = Counter(r["op_name"].lower() for r in done)
        assert {k: v for k, v in e["ops_accepted"].items() if v} == dict(ops)
        accepted += ops
        using.update(ops.keys())
        hit = e["collided_with"]
        if e["hit_kind"] == "edited_car":  # only an edit of its slot changes a car's track
            assert hit in {r["slot"] for r in done} and e["hit_ops"]
        if e["hit_kind"] == "region":
            final = load_file(d / "final.scn.safetensors")
            assert bool(final["region_valid"][0, -hit - 1])
            assert e["hit_ops"] == (["undrivable"] if e["hit_edited"] else [])
            if e["hit_edited"]:
                assert ops["undrivable"] > 0
    for op in EDIT_OPS:
        assert f["all"]["operations"][op] == {"accepted": accepted[op], "episodes": using[op]}
    md = (run_constant / "report.md").read_text()
    assert "## Failures: what was hit, how, by which edits" in md
    section = md.split("## Failures: what was hit, how, by which edits")[1].split("\n## ")[0]
    a, z = f["all"], f["at_fault"]
    assert f"| region | {a['hit']['region']} / {z['hit']['region']} |" in section
    assert f"| all | {a['episodes']} / {z['episodes']} |" in section
    u = a["operations"]["undrivable"]
    assert f"| undrivable | {u['accepted']} | {u['episodes']} |" in section
    assert f"from {a['bases']['distinct']} distinct base scenes" in section


def test_hit_kinds_of_a_hand_edited_scene():
    """The final scene against its base: a changed track and a filled slot are edited cars, a
    car as logged (its padding aside) is not; a region added is an edited one."""
    from marl_edit.edits.base import Op
    from marl_edit.edits.log import EditLog, EditRecord
    from marl_edit.evaluation.measure import failure_breakdown, hit_object
    from marl_edit.sources.synthetic import AgentSpec, make_scenario

    cars = [AgentSpec(x=10.0 * i, y=4.0 * (i % 2), speed=20.0) for i in range(4)]
    full = make_scenario(cars, regions=[(60.0, 0.0, 0.0, 4.0, 2.0), (90.0, 4.0, 0.0, 4.0, 2.0)])
    valid = full.agent_valid.clone()
    valid[0, 3] = False  # slot 3 empty in the base
    base = full.replace(agent_valid=valid, region_valid=torch.tensor([[True, False]]))
    xy = base.agent_xy.clone()
    xy[0, 1, 5:, 1] += 0.5  # car 1 perturbed
    xy[0, 2, :, 0] += torch.where(base.agent_valid[0, 2], 0.0, 99.0)  # car 2: padding only
    xy[0, 3] += 1.0  # garbage of the empty slot, then filled
    final = base.replace(agent_xy=xy, agent_valid=full.agent_valid, region_valid=full.region_valid)

    def rec(op: Op, slot: int, accepted: bool = True) -> EditRecord:
        return EditRecord(int(op), slot, (0.0,), 0, accepted, 0, slot)

    log = EditLog(
        "b",
        (rec(Op.PERTURB, 1), rec(Op.RECONFIGURE, 2, False), rec(Op.ADD, 3), rec(Op.UNDRIVABLE, -1)),
    )

    def hit(code: int) -> dict:
        row = {"episode": 0, "collided": True, "invalid": False, "collided_with": code}
        return hit_object(row, base, final, log)

    assert hit(1) == {"hit_kind": "edited_car", "hit_edited": True, "hit_ops": ["perturb"]}
    assert hit(2) == {"hit_kind": "unedited_car", "hit_edited": False, "hit_ops": []}
    assert hit(3) == {"hit_kind": "edited_car", "hit_edited": True, "hit_ops": ["add"]}
    assert hit(-1) == {"hit_kind": "region", "hit_edited": False, "hit_ops": []}
    assert hit(-2) == {"hit_kind": "region", "hit_edited": True, "hit_ops": ["undrivable"]}
    calm = {"episode": 0, "collided": False, "invalid": False, "collided_with": 0}
    assert hit_object(calm, base, final, log)["hit_kind"] is None
    with pytest.raises(RuntimeError, match="hit agent 5"):
        hit(5)

    def row(i, base_id, code, contact, at_fault, collided=True, **ops):
        r = {"episode": i, "collided": collided, "invalid": False, "collided_with": code}
        r.update(base_id=base_id, contact=contact, at_fault=at_fault)
        r["ops_accepted"] = {"perturb": 0, "add": 0, "reconfigure": 0, "undrivable": 0, **ops}
        return r | hit_object(r, base, final, log)

    rows = [
        row(0, "b1", 1, "rear", False, perturb=1, undrivable=2),
        row(1, "b1", -2, "front", True, undrivable=1),
        row(2, "b2", 2, "side", True),
        row(3, "b1", 3, "front", True, add=1, undrivable=1),
        row(4, "b3", 0, "none", False, collided=False, perturb=3),
    ]
    f = failure_breakdown(rows)
    a, z = f["all"], f["at_fault"]
    assert a["episodes"] == 4 and z["episodes"] == 3
    assert a["hit"] == {"region": 1, "edited_car": 2, "unedited_car": 1}
    assert z["hit"] == {"region": 1, "edited_car": 1, "unedited_car": 1}
    assert a["hit_x_contact"]["edited_car"] == {"front": 1, "rear": 1, "side": 0}
    assert a["regions_added_by_edits"] == 1 and a["edited_car_hits_by_op"] == {
        "add": 1,
        "perturb": 1,
    }
    assert a["operations"]["undrivable"] == {"accepted": 4, "episodes": 3}
    assert a["operations"]["perturb"] == {"accepted": 1, "episodes": 1}  # row 4 did not fail
    assert z["operations"]["perturb"] == {"accepted": 0, "episodes": 0}
    assert a["no_accepted_edit"] == 1
    assert a["bases"] == {"distinct": 2, "max_failures_per_base": 3, "max_base_id": "b1"}
    assert z["bases"] == {"distinct": 2, "max_failures_per_base": 2, "max_base_id": "b1"}


def test_the_report_leads_with_the_failure_modes_of_its_analysis(run_a, tmp_path):
    """The job takes its failures apart (``analysis/``): report.md leads with the mode table
    and each cluster's representative (picture and story); the JSON holds the same table, and
    the analysis's time is counted with the others. ``--no-analyze`` writes none of it."""
    s = json.loads((run_a / "report.json").read_text())
    a = s["analysis"]
    saved = json.loads((run_a / a["file"]).read_text())
    assert a["modes"] == saved["modes"] and a["diversity"] == saved["diversity"]
    assert sum(m["count"] for m in a["modes"]) == s["suite_scenarios"]
    md = (run_a / "report.md").read_text()
    assert md.index("## Failures by mode") < md.index("## Collision rates")
    for g in a["clusters"]:
        assert g["story"] in md and g["representative"] in g["story"]
        if g["picture"]:
            assert (run_a / g["picture"]).is_file() and f"]({g['picture']})" in md
    assert s["seconds"]["analysis"] > 0
    out = tmp_path / "plain"
    argv = stress(out, "--episodes", "2", "--num-envs", "2", "--planner", SPEEDING, "--no-analyze")
    assert main(argv) == 0
    assert "analysis" not in json.loads((out / "report.json").read_text())
    assert not (out / "analysis").exists()
