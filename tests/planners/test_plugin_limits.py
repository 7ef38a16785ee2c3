"""Plug-ins contained in time and against their own KeyboardInterrupt (``planners.containment``):
a call past its time limit is interrupted and stops the job with one line naming the planner,
the limit and ``time_limit_s`` (exit code 2); a ``KeyboardInterrupt`` raised by the plug-in
itself is its failure (invalid rows; one line and exit 2 at import or ``__init__``); the
user's Ctrl-C (a real SIGINT) still stops the job with its partial report (exit code 130), even
where the plug-in swallows it."""

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from marl_edit.cli import main
from marl_edit.planners import (
    DEFAULT_TIME_LIMIT_S,
    PlannerSpecError,
    PlannerTimeoutError,
    load,
)
from marl_edit.planners.containment import contain
from marl_edit.sim.rollout import rollout

ROOT = Path(__file__).resolve().parents[2]
PLUGINS = Path(__file__).resolve().parent / "plugins"


def spec(name: str) -> str:
    """``file.py:Class`` of a plug-in in tests/planners/plugins (absolute path)."""
    return f"{PLUGINS / name}"


# the `scenarios` fixture: tests/planners/conftest.py


def handlers() -> tuple:
    """The process's SIGINT and SIGALRM handlers and its real-time timer."""
    return (
        signal.getsignal(signal.SIGINT),
        signal.getsignal(signal.SIGALRM),
        signal.getitimer(signal.ITIMER_REAL),
    )


def child_env(tmp_path, **extra) -> dict:
    """The environment of a CLI child: one thread, its own cache."""
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MARL_EDIT_CACHE": str(tmp_path / "cache"),
        **extra,
    }


def cli(tmp_path, *args, timeout=300) -> subprocess.CompletedProcess:
    """``python -m marl_edit.cli ARGS`` in the repository root (a timeout: never hang)."""
    return subprocess.run(
        [sys.executable, "-m", "marl_edit.cli", *args],
        cwd=ROOT,
        env=child_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def stress_args(out, planner: str, episodes: int = 4, num_envs: int = 4) -> list[str]:
    return [
        "stress", "--planner", planner, "--episodes", str(episodes), "--num-envs", str(num_envs),
        "--pool-size", "4", "--out", str(out), "--quiet", "--json",
    ]  # fmt: skip


# ------------------------------------------------------------------------------ the limit
@pytest.mark.parametrize(
    "name, what",
    [
        ("hangs.py:HangsInAct", "act"),  # a pure-Python loop
        ("hangs.py:SleepsInAct", "act"),  # a sleep of an hour
        ("hangs.py:HangsInReset", "reset"),
        ("hangs.py:SwallowsTheInterruption", "act"),  # catches it, returns 1.5 s late
    ],
)
def test_a_call_past_the_limit_stops_the_drive_with_one_clear_error(scenarios, name, what):
    before = handlers()
    planner = load(spec(name))
    assert planner.time_limit_s == 0.5  # the class's time_limit_s
    t = time.monotonic()
    with pytest.raises(PlannerTimeoutError) as e:
        rollout(scenarios, planner, 10)
    assert time.monotonic() - t < 5.0
    text = str(e.value)
    assert text.startswith(f"planner {spec(name)!r}: {what} ran past its time limit of 0.5 s")
    assert "time_limit_s" in text and "\n" not in text
    assert handlers()[:2] == before[:2] and handlers()[2] == (0.0, 0.0)
    # the plug-in is not called again: the next drive fails at once, with the same line
    t = time.monotonic()
    with pytest.raises(PlannerTimeoutError, match="ran past its time limit of 0.5 s"):
        rollout(scenarios, planner, 10)
    assert time.monotonic() - t < 0.4


def test_load_sets_the_limit_and_a_bad_one_is_a_spec_error(scenarios):
    assert load(spec("constant.py:ConstantSpeed")).time_limit_s == DEFAULT_TIME_LIMIT_S == 60.0
    planner = load(spec("hangs.py:HangsInAct"), time_limit_s=0.2)
    with pytest.raises(PlannerTimeoutError, match=r"act ran past its time limit of 0\.2 s"):
        rollout(scenarios, planner, 10)
    assert load(spec("constant.py:ConstantSpeed"), time_limit_s=math.inf).time_limit_s == math.inf
    for bad in (0, -1.0, math.nan, "fast", True):
        with pytest.raises(PlannerSpecError, match="time_limit_s must be a number of seconds"):
            load(spec("constant.py:ConstantSpeed"), time_limit_s=bad)


def test_the_environment_sets_the_limit_for_every_job(scenarios, monkeypatch):
    """MARL_EDIT_PLANNER_TIME_LIMIT overrides the plug-in's own time_limit_s (0.5 s here);
    a bad value names the variable."""
    from marl_edit.errors import MarlEditError
    from marl_edit.planners.plugin import TIME_LIMIT_ENV

    monkeypatch.setenv(TIME_LIMIT_ENV, "0.25")
    planner = load(spec("hangs.py:HangsInAct"))
    assert planner.time_limit_s == 0.25
    with pytest.raises(PlannerTimeoutError, match=rf"0\.25 s per call.*{TIME_LIMIT_ENV}=SECONDS"):
        rollout(scenarios, planner, 10)
    monkeypatch.setenv(TIME_LIMIT_ENV, "inf")
    assert load(spec("constant.py:ConstantSpeed")).time_limit_s == math.inf
    assert load(spec("constant.py:ConstantSpeed"), time_limit_s=3.0).time_limit_s == 3.0
    for bad in ("0", "-2", "nan", "soon"):
        monkeypatch.setenv(TIME_LIMIT_ENV, bad)
        with pytest.raises(MarlEditError, match=rf"{TIME_LIMIT_ENV}: must be a number of seconds"):
            load(spec("constant.py:ConstantSpeed"))


def test_the_limit_holds_outside_the_main_thread(scenarios):
    """No signals there: a watchdog thread interrupts the pure-Python loop."""
    got = {}

    def drive():
        try:
            rollout(scenarios, load(spec("hangs.py:HangsInAct")), 10)
        except PlannerTimeoutError as e:
            got["error"] = str(e)

    t = time.monotonic()
    thread = threading.Thread(target=drive, daemon=True)
    thread.start()
    thread.join(timeout=30)
    assert not thread.is_alive(), "the plug-in's loop was not interrupted"
    assert "act ran past its time limit of 0.5 s" in got["error"]
    assert time.monotonic() - t < 10


def test_a_timer_of_someone_else_is_kept():
    fired = []
    old = signal.signal(signal.SIGALRM, lambda *a: fired.append(time.monotonic()))
    try:
        signal.setitimer(signal.ITIMER_REAL, 30.0)  # later than the call's limit: put back
        assert contain(lambda: None, limit_s=1.0).error is None
        left, _ = signal.getitimer(signal.ITIMER_REAL)
        assert 29.0 < left <= 30.0
        signal.setitimer(signal.ITIMER_REAL, 0.2)  # sooner: it fires, in the call, as set
        call = contain(time.sleep, 0.5, limit_s=10.0)
        assert fired and not call.timed_out and call.error is None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


def test_a_hanging_planner_object_stops_the_python_api():
    from marl_edit.evaluation import stress_test

    hangs = load(spec("hangs.py:HangsInAct")).planner  # the bare plug-in object
    with pytest.raises(PlannerTimeoutError, match="HangsInAct': act ran past its time limit"):
        stress_test(hangs, "highway", episodes=2, num_envs=2, pool_size=4)


@pytest.mark.parametrize("job", ["stress", "play"])
def test_a_hanging_plugin_stops_the_cli_job_with_one_line_and_exit_2(tmp_path, job):
    """The real CLI: a plug-in whose act loops forever (limit 0.5 s) ends the job in seconds,
    exit code 2, one line naming the planner, the limit and the field."""
    planner = spec("hangs.py:HangsInAct")
    if job == "stress":
        args = stress_args(tmp_path / "s", planner)
    else:
        args = ["play", "--planner", planner, "--episodes", "2", "--quiet", "env.pool_size=2"]
    run = cli(tmp_path, *args)
    assert run.returncode == 2, run.stderr
    err = run.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in run.stderr, run.stderr
    assert f"planner {planner!r}: act ran past its time limit of 0.5 s per call" in err[0]
    assert "time_limit_s" in err[0]
    assert not (tmp_path / "s" / "report.json").exists()


def test_a_plugin_hanging_in_worker_processes_stops_the_job(tmp_path):
    """``stress --workers 2``: the plug-in drives its bases here and hangs in the workers,
    whose main threads time it out as this process does; the error comes back as one line."""
    planner = spec("hangs.py:HangsInWorkers")
    run = cli(tmp_path, *stress_args(tmp_path / "s", planner, num_envs=2), "--workers", "2")
    assert run.returncode == 2, run.stderr
    err = run.stderr.strip().splitlines()
    assert len(err) == 1 and "HangsInWorkers': act ran past its time limit of 0.5 s" in err[0]


# ------------------------------------------------------------------------------ its own Ctrl-C
def _contained(fn):
    """``fn()``, failing the test (rather than stopping pytest) if a KeyboardInterrupt escapes."""
    try:
        return fn()
    except KeyboardInterrupt as e:
        pytest.fail(f"the plug-in's own KeyboardInterrupt escaped: {e!r}")


@pytest.mark.parametrize("name, what", [("InterruptOnAct", "act"), ("InterruptOnReset", "reset")])
def test_a_plugins_own_keyboard_interrupt_makes_its_rows_invalid(scenarios, name, what):
    planner = load(spec(f"interrupts.py:{name}"))
    out = _contained(lambda: rollout(scenarios, planner, 10))
    assert out.invalid.all() and set(planner.reasons) == {0, 1, 2, 3}
    reason = f"the planner's {what} raised KeyboardInterrupt: the planner's own"
    assert all(r == reason for r in planner.reasons.values())


def test_a_plugins_own_keyboard_interrupt_is_an_invalid_drive_in_the_jobs(tmp_path, capsys):
    """As for any failing plug-in: ``stress`` reports every drive invalid and exits 0; ``play``
    names KeyboardInterrupt in each episode's reason."""
    planner = spec("interrupts.py:InterruptOnAct")
    assert main(stress_args(tmp_path / "s", planner)) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["invalid_episodes"] == 4 and s["base"]["invalid"] == s["base"]["drives"] == 4
    assert s["stressed"]["valid"] == 0 and (tmp_path / "s" / "report.json").is_file()
    argv = ["play", "--planner", planner, "--episodes", "2", "--json", "--quiet"]
    assert main([*argv, "env.pool_size=2"]) == 0
    p = json.loads(capsys.readouterr().out)
    assert p["invalid_episodes"] == 2
    assert all(
        "KeyboardInterrupt: the planner's own" in r["invalid_reason"] for r in p["per_episode"]
    )


@pytest.mark.parametrize(
    "name, why",
    [
        ("interrupt_at_import.py:Never", "raised KeyboardInterrupt: the planner's own, at import"),
        ("interrupts.py:InterruptOnInit", r"\(KeyboardInterrupt: the planner's own\)"),
    ],
)
def test_a_plugins_own_keyboard_interrupt_while_loading_is_one_line_and_exit_2(capsys, name, why):
    with pytest.raises(PlannerSpecError, match=why):
        _contained(lambda: load(spec(name)))
    assert main(["stress", "--planner", spec(name), "--episodes", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and name.split(":")[0] in err[0] and "KeyboardInterrupt" in err[0]


def test_a_sigint_during_a_call_is_the_users_even_where_the_plugin_swallows_it():
    def interrupted():
        signal.raise_signal(signal.SIGINT)  # as a Ctrl-C: Python raises KeyboardInterrupt

    def swallowed():
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass

    def own():
        raise KeyboardInterrupt("own")

    before = handlers()
    for fn in (interrupted, swallowed):
        with pytest.raises(KeyboardInterrupt):
            contain(fn, limit_s=10.0)
        assert handlers()[:2] == before[:2]
    call = _contained(lambda: contain(own, limit_s=10.0))
    assert isinstance(call.error, KeyboardInterrupt) and not call.timed_out
    assert handlers()[:2] == before[:2]


@pytest.mark.parametrize("name", ["SlowBrake", "SwallowsCtrlC"])
def test_the_users_ctrl_c_during_act_leaves_the_partial_stress_report(tmp_path, name):
    """A real SIGINT to ``marl-edit stress`` while the plug-in's act runs (its 105th act sleeps
    2 s, after the bases and a first chunk of 2 episodes): exit code 130 and the valid partial
    report, also where the plug-in catches the KeyboardInterrupt and drives on."""
    out, marker = tmp_path / "s", tmp_path / "acting"
    env = child_env(tmp_path, MARL_EDIT_TEST_MARKER=str(marker), MARL_EDIT_TEST_CALLS="105")
    argv = stress_args(out, spec(f"slow.py:{name}"), episodes=20, num_envs=2)
    proc = subprocess.Popen(
        [sys.executable, "-m", "marl_edit.cli", *argv],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # a child of a background job (CI under nohup or '&') inherits SIGINT ignored
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 240
        while not marker.exists() and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        assert marker.exists(), "the plug-in never reached its sleeping act"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    s = json.loads((out / "report.json").read_text())
    assert s["interrupted"] is True and 1 <= s["episodes"] < 20
    assert s["invalid_episodes"] == 0 and s["base"]["invalid"] == 0
