"""Hostile input files: every kind of file a job reads, damaged (truncated, emptied, random
bytes, a NUL byte, a PNG header) or holding a bad value (NaN, inf, a wrong type, a wrong shape,
a huge number), gives exit code 1 or 2 and ONE line on stderr naming the file (and the field
where there is one), never a traceback, never a number made of garbage.

Files: editor checkpoints (``generate`` / ``play`` / ``stress`` / ``train --init`` /
``--resume``), training checkpoints (``pretrain planner-ppo`` resuming), PPO planner weights
(``cotrain --planner``), the IL / encoder / plausibility / anchor files (their loaders, and the
encoder through ``train``), eval cells (``eval`` resuming), YAML configs (``--config``),
recordings (``recordings summarize`` / ``png``), datasets (``pretrain anchors --dataset``:
``manifest.json``, ``windows.scn.safetensors``, ``index.safetensors``). Suites, ``scenario.json``
and edit logs are another test's (``tests/test_suite.py``, ``tests/jobs``).

Each job runs in this process (``marl_edit.cli.main``) on the cheapest options; a damaged file
is refused before any simulation, so each case costs a fraction of a second.
"""

import json
import math
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.errors import MarlEditError
from marl_edit.testing import corruption as X

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "marl_edit" / "assets"
CONFIGS = ROOT / "configs"
EDITOR = ASSETS / "editor_highway_idm.pt"

pytestmark = pytest.mark.usefixtures("_one_thread")


@pytest.fixture(scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def refused(capsys, argv: list[str], *named) -> str:
    """Run ``argv``; assert exit code 1 or 2 and one stderr line (no traceback) naming each of
    ``named``; returns the line."""
    try:
        rc = main([str(a) for a in argv])
    except BaseException as e:  # noqa: BLE001 - what reaches here would be a traceback
        pytest.fail(f"{argv[:2]}: raised {type(e).__name__}: {e}")
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc in (1, 2), (rc, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    for name in named:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]


def library_refuses(load, path: Path, *named) -> str:
    """``load(path)`` raises a MarlEditError (one line) naming ``path`` and each of ``named``."""
    with pytest.raises(MarlEditError) as e:
        load(path)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and str(path) in msg, msg
    for name in named:
        assert name in msg, (name, msg)
    return msg


def write_bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ----------------------------------------------------------------------------- editor checkpoints
@pytest.fixture(scope="module")
def editor():
    return torch.load(EDITOR, weights_only=True)


def _nan_actor(ck):
    k = X.first_float_key(ck["actor"])
    return X.with_entry(ck, ("actor", k), torch.full_like(ck["actor"][k], math.nan)), f"actor.{k}"


def _editor_cases():
    """(name, ck -> (corrupted checkpoint, what the message must name))."""

    def actor_entry(key, value):
        return lambda ck: (X.with_entry(ck, ("actor", key), value), key)

    return {
        "nan weight": _nan_actor,
        "inf weight": lambda ck: (
            X.with_entry(ck, ("actor", "meta_head.bias"), torch.full((5,), math.inf)),
            "actor.meta_head.bias",
        ),
        "wrong shape": actor_entry("meta_head.weight", torch.zeros(3, 3)),
        "missing key": lambda ck: (
            {**ck, "actor": {k: v for k, v in ck["actor"].items() if k != "meta_head.bias"}},
            "meta_head.bias",
        ),
        "unknown key": actor_entry("bogus", torch.zeros(1)),
        "string weight": actor_entry("meta_head.bias", "abc"),
        "integer weight": actor_entry("meta_head.bias", torch.zeros(5, dtype=torch.long)),
        "param head not a matrix": actor_entry("param_head.weight", torch.zeros(11)),
        "actor a list": lambda ck: (X.with_entry(ck, "actor", [1, 2]), "'actor'"),
        "huge width": lambda ck: (
            X.with_entry(ck, "actor_kwargs.hidden_dims", [10**12]),
            "trunk.0.weight",
        ),
        "huge encoder": lambda ck: (
            X.with_entry(ck, "actor_kwargs.encoder.hidden", 10**12),
            "actor_kwargs",
        ),
        "distribution a list": lambda ck: (
            X.with_entry(ck, "actor_kwargs.distribution_cfg", [1]),
            "distribution_cfg",
        ),
        "distribution names a class": lambda ck: (
            X.with_entry(ck, "actor_kwargs.distribution_cfg", {"class_name": "os:getcwd"}),
            "class_name",
        ),
        "nan init_std": lambda ck: (
            X.with_entry(ck, "actor_kwargs.distribution_cfg.init_std", math.nan),
            "actor_kwargs",
        ),
        "env a string": lambda ck: (X.with_entry(ck, "env", "abc"), "'env'"),
        "env bad value": lambda ck: (X.with_entry(ck, "env.num_envs", "abc"), "env.num_envs"),
        "env unknown key": lambda ck: (X.with_entry(ck, "env.bogus", 1), "env.bogus"),
        "planner not a spec": lambda ck: (X.with_entry(ck, "planner", "bogus"), "'planner'"),
        "planner a number": lambda ck: (X.with_entry(ck, "planner", 5), "'planner'"),
        "huge iteration": lambda ck: (X.with_entry(ck, "iteration", 10**30), "'iteration'"),
        "negative iteration": lambda ck: (X.with_entry(ck, "iteration", -1), "'iteration'"),
        "top level a list": lambda ck: ([1, 2], "top level"),
        "top level a tensor": lambda ck: (torch.zeros(3), "top level"),
        "wrong format": lambda ck: (X.with_entry(ck, "format", "x"), "'format'"),
        "overflowing weights": lambda ck: (
            {**ck, "actor": X.scaled_floats(ck["actor"], 1e30, skip=("norm", "log_std"))},
            "non-finite action logits",
        ),
    }


EDITOR_CASES = _editor_cases()


def _generate(ck_path: Path, out: Path) -> list:
    return ["generate", "--checkpoint", ck_path, "--n", 1, "--num-envs", 1, "--out", out,
            "--quiet", "recording.mode=off"]  # fmt: skip


@pytest.mark.parametrize("name", list(X.BYTE_CORRUPTIONS))
def test_a_damaged_editor_file_is_one_line(name, tmp_path, capsys):
    f = write_bytes(tmp_path / "ck.pt", X.BYTE_CORRUPTIONS[name](EDITOR.read_bytes()))
    refused(capsys, _generate(f, tmp_path / "out"), f)


@pytest.mark.parametrize("name", list(EDITOR_CASES))
def test_a_bad_editor_checkpoint_is_one_line_naming_the_field(name, editor, tmp_path, capsys):
    ck, field = EDITOR_CASES[name](editor)
    f = tmp_path / "ck.pt"
    torch.save(ck, f)
    refused(capsys, _generate(f, tmp_path / "out"), f, field)


def test_a_nan_editor_is_refused_by_every_job_that_loads_one(editor, tmp_path, capsys):
    ck, field = _nan_actor(editor)
    f = tmp_path / "nan.pt"
    torch.save(ck, f)
    train = ["train", "--config", CONFIGS / "editor_ci.yaml", f"output={tmp_path / 'tr'}"]
    for argv in (
        ["play", "--editor", f, "--episodes", 1, "env.pool_size=2", "--quiet",
         "recording.mode=off"],
        ["stress", "--checkpoint", f, "--episodes", 1, "--num-envs", 1, "--pool-size", 2,
         "--out", tmp_path / "st", "--quiet"],
        [*train, "--init", f],
        [*train, "--resume", f],
    ):  # fmt: skip
        refused(capsys, argv, f, field)


class _Alg:
    """The parts of rsl-rl's PPO that :func:`editor_weights.restore` uses."""

    def __init__(self):
        torch.manual_seed(0)
        self.actor, self.critic = torch.nn.Linear(2, 3), torch.nn.Linear(2, 1)
        self.optimizer = torch.optim.Adam([*self.actor.parameters(), *self.critic.parameters()])

    def load(self, d: dict, cfg, strict: bool) -> None:
        self.actor.load_state_dict(d["actor_state_dict"], strict=strict)
        self.critic.load_state_dict(d["critic_state_dict"], strict=strict)
        self.optimizer.load_state_dict(d["optimizer_state_dict"])


@pytest.mark.parametrize(
    "key, value, named",
    [
        ("critic", {}, "field 'critic' does not fit: key 'weight' is missing"),
        ("actor.weight", torch.zeros(2, 2), "key 'weight' has shape (2, 2), expected (3, 2)"),
        ("optimizer", {}, "field 'optimizer' does not fit"),
        ("optimizer.param_groups.0.lr", math.nan, "param_groups[0].lr is nan"),
        ("rng", {}, "field 'rng.torch' is missing"),
        ("rng.env", torch.zeros(3, dtype=torch.uint8), "field 'rng.env' does not fit"),
    ],
)
def test_resuming_an_editor_names_what_does_not_fit(key, value, named):
    from marl_edit.models import editor_weights

    class Runner:
        alg = _Alg()
        current_learning_iteration = 0

    alg, gen = Runner.alg, torch.Generator().manual_seed(0)
    ck = {
        "actor": alg.actor.state_dict(), "critic": alg.critic.state_dict(),
        "optimizer": alg.optimizer.state_dict(), "iteration": 3,
        "rng": {"torch": torch.get_rng_state(), "env": gen.get_state()},
    }  # fmt: skip
    editor_weights.restore(ck, "ok.pt", Runner, gen)
    assert Runner.current_learning_iteration == 3
    with pytest.raises(editor_weights.EditorCheckpointError) as e:
        editor_weights.restore(X.with_entry(ck, key, value), "bad.pt", Runner, gen)
    assert str(e.value).startswith("bad.pt: ") and named in str(e.value), str(e.value)


# ----------------------------------------------------------------------------- training checkpoints
def _training_checkpoint(name: str, **changes) -> dict:
    ck = {"format": "marl_edit.training_checkpoint", "version": 1, "name": name, "epoch": 1,
          "fingerprint": {}, "model": {"w": torch.zeros(2)}, "optimizer": {}, "rng": {},
          "extra": {}}  # fmt: skip
    ck.update(changes)
    return ck


TRAINING_CASES = {
    "nan model": (_training_checkpoint("planner-ppo", model={"w": torch.tensor([math.nan])}),
                  "model.w"),
    "model a list": (_training_checkpoint("planner-ppo", model=[1]), "'model'"),
    "model value a string": (_training_checkpoint("planner-ppo", model={"w": "x"}), "model.w"),
    "huge epoch": (_training_checkpoint("planner-ppo", epoch=10**30), "'epoch'"),
    "another job's": (_training_checkpoint("forecast"), "'name'"),
    "rng a string": (_training_checkpoint("planner-ppo", rng={"torch": "x"}), "rng.torch"),
}  # fmt: skip


@pytest.mark.parametrize("name", [*X.BYTE_CORRUPTIONS, *TRAINING_CASES])
def test_a_bad_training_checkpoint_is_one_line(name, tmp_path, capsys):
    out = tmp_path / "ppo"
    out.mkdir()
    f = out / "checkpoint-planner-ppo.pt"
    if name in X.BYTE_CORRUPTIONS:
        torch.save(_training_checkpoint("planner-ppo"), f)
        f.write_bytes(X.BYTE_CORRUPTIONS[name](f.read_bytes()))
        field = ""
    else:
        ck, field = TRAINING_CASES[name]
        torch.save(ck, f)
    argv = ["pretrain", "planner-ppo", "--config", CONFIGS / "planner_ppo.ci.yaml", f"output={out}"]
    refused(capsys, argv, f, field)


def _tiny_checkpoint(path: Path):
    """A real checkpoint of a small model and Adam, one step taken; (model, optimizer, gen)."""
    from marl_edit import checkpoint

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    gen = torch.Generator().manual_seed(1)
    checkpoint.save(path, name="tiny", epoch=1, fingerprint={"a": 1}, model=model,
                    optimizer=opt, generators={"batches": gen})  # fmt: skip
    return model, opt, gen


@pytest.mark.parametrize(
    "key, value, named",
    [
        (("model", "0.weight"), torch.zeros(2, 2), "key '0.weight' has shape (2, 2)"),
        (("model", "0.weight"), torch.zeros(4, 3, dtype=torch.long), "key '0.weight' has dtype"),
        ("model.bogus", torch.zeros(1), "key 'bogus' is unknown"),
        ("optimizer.param_groups.0.lr", math.nan, "param_groups[0].lr is nan"),
        ("optimizer.param_groups", [], "0 param_groups, expected 1"),
        ("optimizer.state.0.exp_avg", torch.zeros(7), "state.0.exp_avg has shape (7,)"),
        ("optimizer.state", "abc", "'optimizer' does not fit"),
        ("rng.batches", torch.zeros(3, dtype=torch.uint8), "rng.batches"),
    ],
)
def test_a_training_checkpoint_that_does_not_fit_names_the_key(key, value, named, tmp_path):
    from marl_edit import checkpoint

    f = tmp_path / "ck.pt"
    model, opt, gen = _tiny_checkpoint(f)
    torch.save(X.with_entry(torch.load(f, weights_only=True), key, value), f)

    def restore(path):
        checkpoint.load(path, name="tiny", fingerprint={"a": 1}).restore(
            model, opt, {"batches": gen}
        )

    library_refuses(restore, f, named)


def _cotrain_extra() -> dict:
    """The ``extra`` of a co-training checkpoint (``CoTrainer.save_round``), made by hand."""
    return {
        "planner_optimizer": {"state": {}, "param_groups": []},
        "learning_rate": {"editor": 3e-4, "planner": 3e-4},
        "iteration": {"editor": 2, "planner": 2},
        "buffer": {"tensors": {}, "size": 0, "cursor": 0, "added": 0},
        "history": [],
        "before": {"heldout": {"at_fault": {"rate": 0.1, "k": 1, "n": 10}},
                   "normal": {"collision": {"rate": 0.0}, "mean_speed": 20.0}},
        "times": {"pool": 1.5},
    }  # fmt: skip


@pytest.mark.parametrize(
    "key, value, named",
    [
        ("learning_rate.editor", math.nan, "extra.learning_rate.editor"),
        ("learning_rate", "abc", "extra.learning_rate"),
        ("iteration.planner", 10**30, "extra.iteration.planner"),
        ("buffer.size", -1, "extra.buffer.size"),
        ("buffer.tensors", [1], "extra.buffer.tensors"),
        ("history", None, "extra.history"),
        ("before.normal", {}, "extra.before"),
        ("times.pool", math.inf, "extra.times.pool"),
    ],
)
def test_a_bad_cotrain_checkpoint_extra_names_the_field(key, value, named):
    from marl_edit.checkpoint import CheckpointError
    from marl_edit.training.cotrain import check_resume_extra

    check_resume_extra(_cotrain_extra(), Path("ck.pt"))
    with pytest.raises(CheckpointError, match=rf"^ck\.pt: field '{named}'"):
        check_resume_extra(X.with_entry(_cotrain_extra(), key, value), Path("ck.pt"))


# ----------------------------------------------------------------------------- model files
def _asset_cases(asset: str, state_key: str):
    data = torch.load(ASSETS / asset, weights_only=True)
    k = X.first_float_key(data[state_key])
    return {
        "nan": (X.with_entry(data, (state_key, k), data[state_key][k] * math.nan), k),
        "shape": (X.with_entry(data, (state_key, k), torch.zeros(1, 1, 1)), k),
        "missing": ({**data, state_key: {a: b for a, b in data[state_key].items() if a != k}}, k),
        "string": (X.with_entry(data, (state_key, k), "abc"), k),
        "not a mapping": (X.with_entry(data, state_key, [1]), state_key),
    }


def _loaders():
    from marl_edit.models.forecast import load_encoder
    from marl_edit.planners import imitation, ppo
    from marl_edit.plausibility.loading import load_model

    return {
        "planner_ppo.pt": (ppo.load_weights, "state_dict"),
        "planner_il.pt": (imitation.load_weights, "state_dict"),
        "vectornet_forecast.pt": (load_encoder, "state_dict"),
        "plausibility_cvae.pt": (load_model, "state_dict"),
    }


@pytest.mark.parametrize("asset", ["planner_ppo.pt", "planner_il.pt", "vectornet_forecast.pt",
                                   "plausibility_cvae.pt"])  # fmt: skip
def test_a_bad_model_file_is_refused_by_its_loader_naming_the_key(asset, tmp_path):
    load, state_key = _loaders()[asset]
    for name, data in X.BYTE_CORRUPTIONS.items():
        f = write_bytes(tmp_path / f"{name}.pt", data((ASSETS / asset).read_bytes()))
        library_refuses(load, f)
    for name, (data, key) in _asset_cases(asset, state_key).items():
        f = tmp_path / f"{name}.pt"
        torch.save(data, f)
        library_refuses(load, f, key)


def test_huge_widths_in_a_model_file_allocate_nothing(tmp_path):
    from marl_edit.models.forecast import load_encoder
    from marl_edit.planners import imitation, ppo
    from marl_edit.plausibility.loading import load_model

    for asset, load, key in [
        ("planner_ppo.pt", ppo.load_weights, "hidden_dims"),
        ("vectornet_forecast.pt", load_encoder, "config.ffn"),
        ("planner_il.pt", imitation.load_weights, "encoder_config.ffn"),
        ("plausibility_cvae.pt", load_model, "config.hidden"),
    ]:
        data = torch.load(ASSETS / asset, weights_only=True)
        f = tmp_path / asset
        torch.save(X.with_entry(data, key, [10**9] if key == "hidden_dims" else 10**9), f)
        library_refuses(load, f)


def test_anchor_prototypes_refuse_damage(tmp_path):
    from marl_edit.risk import load_prototypes

    src = ASSETS / "anchors_ngsim_k9.pt"
    for name, damage in X.BYTE_CORRUPTIONS.items():
        library_refuses(
            load_prototypes, write_bytes(tmp_path / f"{name}.pt", damage(src.read_bytes()))
        )
    data = torch.load(src, weights_only=True)
    for value in (data["centers"] * math.nan, torch.zeros(2), "abc"):
        f = tmp_path / "bad.pt"
        torch.save(X.with_entry(data, "centers", value), f)
        library_refuses(load_prototypes, f, "centers")


def test_ppo_weights_given_to_cotrain_are_checked_first(tmp_path, capsys):
    data = torch.load(ASSETS / "planner_ppo.pt", weights_only=True)
    k = X.first_float_key(data["state_dict"])
    for bad, named in [
        (X.with_entry(data, ("state_dict", k), data["state_dict"][k] * math.nan), k),
        (X.with_entry(data, "hidden_dims", [10**9]), "hidden_dims"),
        (X.with_entry(data, ("state_dict", k), torch.zeros(2)), k),
    ]:
        f = tmp_path / "w.pt"
        torch.save(bad, f)
        argv = ["cotrain", "--config", CONFIGS / "cotrain_ci.yaml", "--planner", f,
                f"output={tmp_path / 'co'}"]  # fmt: skip
        refused(capsys, argv, f, named)
        assert not (tmp_path / "co").exists()


def test_a_bad_encoder_given_to_train_is_one_line(tmp_path, capsys):
    data = torch.load(ASSETS / "vectornet_forecast.pt", weights_only=True)
    k = X.first_float_key(data["state_dict"])
    f = tmp_path / "enc.pt"
    torch.save(X.with_entry(data, ("state_dict", k), data["state_dict"][k] * math.nan), f)
    argv = ["train", "--config", CONFIGS / "editor_ci.yaml", f"output={tmp_path / 'tr'}",
            f"policy.encoder_path={f}"]  # fmt: skip
    refused(capsys, argv, f, k)


# ----------------------------------------------------------------------------- eval cells
def _cell() -> dict:
    """A cell of the current format with every field (what ``cells.run_cell`` writes)."""
    from marl_edit.evaluation.comparison import FORMAT, VERSION

    return {
        "bases": 2, "collision": 0.5, "collision_n": 1, "collision_ci": [0.1, 0.9],
        "collision_per_base": [1, 0], "at_fault": 0.0, "at_fault_n": 0,
        "at_fault_ci": [0.0, 0.65], "at_fault_per_base": [0, 0], "region_finals": 0.0,
        "region_finals_n": 0, "at_fault_region": None, "at_fault_region_n": 0,
        "collision_region": 0.0, "collision_region_n": 0, "infeasible": 0, "invalid": 0,
        "l2_il": 4.4, "l2_il_rows": 2, "l2_il_base": 1.3, "l2_av_il": 4.8,
        "jsd": {"speed": 0.01, "accel": 0.01, "jerk": 0.006}, "violations": 0.02, "rollouts": 4,
        "budget_curve": [0.0, 0.5],
        "histograms": {"speed": {"edges": [1.0, 2.0], "base": [1], "final": [1]}},
        "set": "highway", "planner": "idm", "method": "random", "seed": 0, "wall_s": 2.9,
        "ops": ["PERTURB", "TERMINATE"], "suite": 1, "format": FORMAT, "version": VERSION,
        "shared": "0", "fingerprint": "0", "depends": {},
    }  # fmt: skip


CELL_CASES = {
    "string for a number": ("collision", "abc"),
    "string for a mapping": ("jsd", "abc"),
    "nan rate": ("at_fault", math.nan),
    "inf deep inside": ("histograms.speed.edges.1", math.inf),
    "huge count": ("bases", 1e20),
    "negative count": ("rollouts", -1),
    "rate above 1": ("collision", 2.0),
    "list of strings": ("budget_curve", ["a", "b"]),
    "more collisions than bases": ("collision_n", 5),
    "per-base list of another length": ("collision_per_base", [1]),
    "missing field": ("bases", None),
}


def test_a_cell_of_every_field_reads_back(tmp_path):
    from marl_edit.evaluation.cells import read_cell

    f = tmp_path / "c.json"
    f.write_text(json.dumps(_cell()))
    assert read_cell(f, budget=2) == _cell()


@pytest.mark.parametrize("name", [*X.BYTE_CORRUPTIONS, *CELL_CASES])
def test_a_damaged_eval_cell_is_refused_naming_it(name, tmp_path, capsys):
    """A cell the eval would resume from: refused, naming the file and field (a damaged cell
    is never reused, nor silently recomputed over: removing it reruns it)."""
    from marl_edit.evaluation.cells import read_cell

    cells = tmp_path / "out" / "cells"
    cells.mkdir(parents=True)
    f = cells / "highway__idm__random__s0.json"
    text = json.dumps(_cell()).encode()
    field = ""
    if name in X.BYTE_CORRUPTIONS:
        f.write_bytes(X.BYTE_CORRUPTIONS[name](text))
    else:
        field, value = CELL_CASES[name]
        cell = _cell()
        if value is None:
            del cell[field]
        else:
            cell = X.with_entry(cell, field, value)
        f.write_text(json.dumps(cell))  # NaN / Infinity as Python's json writes them
    with pytest.raises(MarlEditError, match="remove it to rerun it"):
        read_cell(f, budget=2)
    argv = ["eval", "--config", CONFIGS / "eval_ci.yaml", "methods=[random]",
            f"out={tmp_path / 'out'}", "--json"]  # fmt: skip
    line = refused(capsys, argv, f, field.split(".")[0])
    assert "remove it to rerun it" in line


# ----------------------------------------------------------------------------- YAML configs
YAML_CASES = {
    "random bytes": X.random_bytes(b"", seed=3),
    "png": X.png_header(b"seed: 1\n"),
    "utf-16": "seed: 3\n".encode("utf-16"),
    "nul byte": b"seed: 3\x00\n",
    "latin-1": "scenarios: caf\xe9\n".encode("latin-1"),
    "truncated mapping": b"seed: [1, 2\n",
    "top level a list": b"- 1\n- 2\n",
    "nan for an int": b"seed: .nan\n",
    "huge int": b"seed: 99999999999999999999999\n",
    "string for an int": b"episodes: many\n",
}


@pytest.mark.parametrize("name", list(YAML_CASES))
def test_a_bad_config_file_is_one_line_naming_it(name, tmp_path, capsys):
    f = write_bytes(tmp_path / "c.yaml", YAML_CASES[name])
    refused(capsys, ["check-config", "play", f], f)
    refused(capsys, ["play", "--config", f, "--episodes", 1], f)


# ----------------------------------------------------------------------------- recordings
def _recording(path: Path, logs, timelines_off: bool = True) -> Path:
    """An .rrd of ``logs`` ((entity, archetype, static) each), as the recorder writes them
    (rerun's own log_time / log_tick off) unless ``timelines_off`` is False."""
    import rerun as rr

    rec = rr.RecordingStream("marl-edit", recording_id=path.stem)
    if timelines_off:
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
    rec.save(str(path))
    rec.set_time("edit_step", sequence=0)
    for entity, archetype, static in logs:
        rec.log(entity, archetype, static=static)
    rec.flush()
    return path


def _good_logs():
    import numpy as np
    import rerun as rr

    box = np.array([[0, 0], [4, 0], [4, 2], [0, 2], [0, 0]], dtype=np.float32)
    return [
        ("meta", rr.TextDocument(json.dumps({"scenario_id": "s", "episode": "0"})), True),
        ("outcome", rr.TextDocument(json.dumps(
            {"collided": True, "at_fault": False, "collided_with": 1, "first_collision": 3})),
         True),
        ("world/av", rr.LineStrips2D([box]), False),
        ("world/lanes", rr.LineStrips2D([box[:2] * 10]), False),
        ("risk/n_safe", rr.Scalars(2.0), False),
    ]  # fmt: skip


def _recording_cases():
    import numpy as np
    import rerun as rr

    def doc(entity, text):
        return lambda logs: (
            [x for x in logs if x[0] != entity] + [(entity, rr.TextDocument(text), True)]
        )

    def add(entity, archetype):
        return lambda logs: [*logs, (entity, archetype, False)]

    nan_box = np.array([[0, 0], [np.nan, 1], [1, 1]], dtype=np.float32)
    return {
        "meta a list": (doc("meta", "[1, 2]"), "'meta'"),
        "meta not JSON": (doc("meta", "{oops"), "'meta'"),
        "meta NaN": (doc("meta", '{"episode": NaN}'), "'meta'"),
        "outcome missing a field": (doc("outcome", '{"collided": true}'), "at_fault"),
        "outcome string for an int": (
            doc(
                "outcome",
                '{"collided": true, "at_fault": false, "collided_with": "x", "first_collision": 3}',
            ),
            "collided_with",
        ),  # fmt: skip
        "outcome huge": (
            doc(
                "outcome",
                '{"collided": true, "at_fault": false, "collided_with": 1e400, '
                '"first_collision": 3}',
            ),
            "collided_with",
        ),  # fmt: skip
        "NaN coordinates": (add("world/av", rr.LineStrips2D([nan_box])), "world/av"),
        "huge coordinates": (
            add("world/lanes", rr.LineStrips2D([nan_box[:1] * 0 + 1e30])),
            "world/lanes",
        ),  # fmt: skip
        "NaN count": (add("risk/n_safe", rr.Scalars(float("nan"))), "risk/n_safe"),
        "anchor not numbered": (
            add("world/av/anchors/x", rr.LineStrips2D([nan_box[:1]])),
            "world/av/anchors/x",
        ),  # fmt: skip
        "slots and boxes differ": (
            add("world/now", rr.LineStrips2D([np.zeros((5, 2)), np.ones((5, 2))], class_ids=[1])),
            "world/now",
        ),
    }


def test_a_good_recording_reads_back_and_a_foreign_one_is_named(tmp_path, capsys):
    good = _recording(tmp_path / "good.rrd", _good_logs())
    assert main(["recordings", "summarize", str(good), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["recordings"][0]["outcome"] == "collision"
    foreign = _recording(tmp_path / "foreign.rrd", _good_logs()[2:], timelines_off=False)
    refused(capsys, ["recordings", "summarize", foreign], foreign, "not a marl-edit recording")


@pytest.mark.parametrize("name", [*X.BYTE_CORRUPTIONS, *_recording_cases()])
def test_a_bad_recording_is_one_line_naming_it(name, tmp_path, capsys):
    f = tmp_path / "r.rrd"
    field = ""
    if name in X.BYTE_CORRUPTIONS:
        good = _recording(tmp_path / "good.rrd", _good_logs())
        write_bytes(f, X.BYTE_CORRUPTIONS[name](good.read_bytes()))
    else:
        change, field = _recording_cases()[name]
        _recording(f, change(_good_logs()))
    refused(capsys, ["recordings", "summarize", f], f, field)
    refused(capsys, ["recordings", "png", f, "--out", tmp_path / "r.png"], f, field)
    assert not (tmp_path / "r.png").exists()


# ----------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A hand-built three-window train dataset (:func:`corruption.ragged_batch`)."""
    from marl_edit import files
    from marl_edit.scenario import io as scenario_io
    from marl_edit.sources import dataset as D

    d = tmp_path_factory.mktemp("dataset") / "ds"
    d.mkdir()
    scenario_io.save(X.ragged_batch(), d / "windows.scn.safetensors")
    index = {
        k: torch.zeros(3, dtype=torch.long) for k in ("source", "start", "ego", "lanes_dropped")
    }
    index["origin"] = torch.zeros(3, 3)
    (d / "index.safetensors").write_bytes(files.safetensors_bytes(index))
    manifest = {"format": D.FORMAT, "version": D.VERSION, "split": "train",
                "sources": [{"path": "synthetic:ragged"}]}  # fmt: skip
    (d / "manifest.json").write_text(json.dumps(manifest))
    assert len(D.load(d)) == 3
    return d


def _dataset_cases(d: Path):
    index = (d / "index.safetensors").read_bytes()
    windows = (d / "windows.scn.safetensors").read_bytes()
    manifest = json.loads((d / "manifest.json").read_text())
    out = {
        f"{f} {name}": (f, damage((d / f).read_bytes()), f)
        for f in ("manifest.json", "index.safetensors", "windows.scn.safetensors")
        for name, damage in X.BYTE_CORRUPTIONS.items()
    }
    out.update({
        "index nan origin": ("index.safetensors",
                             X.safetensors_with(index, "origin", torch.full((3, 3), math.nan)),
                             "origin"),
        "index float start": ("index.safetensors",
                              X.safetensors_with(index, "start", torch.zeros(3)), "start"),
        "index missing": ("index.safetensors", X.safetensors_with(index, "ego", None), "ego"),
        "index wrong rows": ("index.safetensors",
                             X.safetensors_with(index, "ego", torch.zeros(7, dtype=torch.long)),
                             "ego"),
        "windows nan": ("windows.scn.safetensors",
                        X.safetensors_with(windows, "agent_speed",
                                           torch.full_like(X.ragged_batch().agent_speed, math.nan)),
                        "agent_speed"),
        "windows long for float": ("windows.scn.safetensors",
                                   X.safetensors_with(windows, "lane_width",
                                                      X.ragged_batch().lane_width.long()),
                                   "lane_width"),
        "manifest string split": ("manifest.json",
                                  json.dumps(X.with_entry(manifest, "split", 3)).encode(), "split"),
        "manifest sources a string": ("manifest.json",
                                      json.dumps(X.with_entry(manifest, "sources", "x")).encode(),
                                      "sources"),
    })  # fmt: skip
    return out


def test_a_damaged_dataset_is_one_line_naming_the_file(dataset, tmp_path, capsys):
    import shutil

    for name, (file, data, field) in _dataset_cases(dataset).items():
        d = tmp_path / name.replace(" ", "_")
        shutil.copytree(dataset, d)
        write_bytes(d / file, data)
        argv = ["pretrain", "anchors", "--k", 2, "--dataset", d, "--out", d / "a.pt"]
        refused(capsys, argv, d / file, field)


# ----------------------------------------------------------------------------- sizes and seeds
@pytest.mark.parametrize(
    "argv",
    [
        ["stress", "--seed", "99999999999999999999999", "--out", "/nonexistent/never"],
        ["stress", "--episodes", "1e30", "--out", "/nonexistent/never"],
        ["stress", "--pool-size", "1e12", "--out", "/nonexistent/never"],
        ["play", "--episodes", "1e30"],
        ["eval", "n_bases=1e20", "out=/nonexistent/never"],
        ["eval", "n_bases=100000000000000000000", "out=/nonexistent/never"],
    ],
)
def test_huge_sizes_and_seeds_are_one_line(argv, capsys):
    refused(capsys, argv)
