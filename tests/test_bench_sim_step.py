"""tools/bench_sim_step.py keeps working: its quick mode, HEAD against the working tree.

The old side is HEAD exported by ``git archive`` and imported as ``marl_edit_base``; the tool
itself checks that every module of each side comes from its own tree. Here: the op counts are
positive on both sides and the old and new rollouts agree (the tool's equality criterion: same
collision flags, first collision and party hit, final AV state within ``TOL``; exactly 0 when
the working tree's simulator is HEAD's). No timing is asserted.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "tools" / "bench_sim_step.py"


def _is_git_checkout() -> bool:
    if shutil.which("git") is None:
        return False
    probe = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _is_git_checkout(), reason="needs git and a git checkout (git archive)")
def test_quick_mode_counts_ops_and_agrees_with_head(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(TOOL), "--quick", "--base", "HEAD", "--json", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "all from the copy" in proc.stdout
    res = json.loads(out.read_text())
    assert set(res["ops"]) == {"replay", "replay-idm", "idm"}
    for traffic, sides in res["ops"].items():
        for side, counts in sides.items():
            assert counts["all"] > 0 and counts["top"] > 0, (traffic, side, counts)
            assert counts["engine.step"]["all"] > 0, (traffic, side, counts)
            assert counts["IDMPlanner.act"]["all"] > 0, (traffic, side, counts)
    assert len(res["rollout"]) == 3
    for row in res["rollout"]:
        assert row["same_flags"], row
        assert row["max_diff"] <= 1e-5, row
    assert res["ok"]
