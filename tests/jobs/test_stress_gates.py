"""Every final of a ``marl-edit stress`` suite passes every Undrivable gate: the suite files are
read back and each region of each final scenario is judged by the region rules
(:mod:`marl_edit.sim.region_rules`) with the env config the suite records; and the report's
region rule shares over every final (failing or not) are 0.

Runs: the shipped editor against the default IDM planner and against ``il``, and the
uniform-random editor (which places regions on a fifth of its edits) against a planner that
speeds up (so its suite holds failures, many of them with regions)."""

import json
from pathlib import Path

import pytest

from marl_edit.cli import main
from marl_edit.config.loader import build
from marl_edit.env import EnvConfig
from marl_edit.scenario import io as scenario_io
from marl_edit.sim.region_rules import check_regions

PLUGINS = Path(__file__).resolve().parents[1] / "planners" / "plugins"
SPEEDING = f"{PLUGINS / 'speeding.py'}:Speeding"


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/jobs/conftest.py


def gate_violations(out: Path) -> tuple[int, int, list[str]]:
    """(finals read, regions judged, what broke a gate) over the suite of stress folder out."""
    finals = regions = 0
    bad = []
    for folder in sorted((out / "suite").iterdir()):
        meta = json.loads((folder / "scenario.json").read_text())
        env = build(EnvConfig, meta["env_config"], f"{folder}: env_config")
        und = env.edits.undrivable
        final = scenario_io.load(folder / "final.scn.safetensors")
        reacts = final.agent_valid[:, :, final.t_now] if und.reacting_traffic else None
        rules = check_regions(final, rules=und.rules(), reacts=reacts)
        finals += 1
        regions += int(final.region_valid.sum())
        bad += [f"{folder.name}: {k}" for k, v in rules.items() if bool(v.any())]
    return finals, regions, bad


@pytest.mark.parametrize(
    "args",
    [
        ["--episodes", "32"],  # the default: shipped editor vs idm
        ["--episodes", "16", "--planner", "il"],
        ["--episodes", "32", "--checkpoint", "random", "--planner", SPEEDING],
    ],
    ids=["idm", "il", "random-speeding"],
)
def test_every_suite_final_passes_every_gate(tmp_path, args):
    out = tmp_path / "s"
    argv = ["stress", "--out", str(out), "--quiet", "--json", "recording.mode=off", "--no-analyze"]
    argv += list(args)
    assert main(argv) == 0
    finals, regions, bad = gate_violations(out)
    assert bad == []
    s = json.loads((out / "report.json").read_text())
    assert finals == s["suite_scenarios"]
    # every final, failing or not: the report's region rule shares over all of them are 0
    stressed = s["realism"]["rule_violations"]["stressed"]
    region = {k: v for k, v in stressed.items() if k.startswith("region_")}
    assert len(region) == 6 and all(v in (0.0, None) for v in region.values()), region
    if "random" in args:  # this run has failures and regions to judge: the check bites
        assert finals >= 1 and regions >= 1, (finals, regions)
