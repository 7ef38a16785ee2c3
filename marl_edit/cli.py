"""The ``marl-edit`` command: a table of jobs and one generic parser.

    marl-edit JOB [--config FILE.yaml] [key.sub=value ...] [--FLAG VALUE ...] [--json]
    marl-edit check-config JOB FILE.yaml [key.sub=value ...]

Each job (``marl_edit.jobs``) is a typed frozen ``Config`` dataclass and ``run(cfg) -> dict``.
:data:`JOBS` names each job's module and imports it only when that job runs or shows its
``--help``, so ``marl-edit --help`` imports no job (nor torch).
The flags of a job are generated from its ``Config`` by tyro (nested dataclasses become
``--traffic.n-agents``, enums take their values, help text comes from the attribute docstrings).
A config is resolved in this order, later winning: the dataclass defaults, the ``--config``
YAML file (read by ``marl_edit.config``: unknown keys and duplicate keys are refused by name),
the dotted ``key.sub=value`` tokens (values parsed as YAML), then the flags.

Every expected failure (a :class:`~marl_edit.errors.MarlEditError`: a bad value, file, path or
device) prints ONE line on stderr naming the option, file or value, and exits with code 2;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import re
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path

from marl_edit.config import ConfigError, load_config, parse_override, to_dict
from marl_edit.errors import MarlEditError

PROG = "marl-edit"
OVERRIDE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*=")
"""A positional ``key.sub=value`` token."""
COMMON_HELP = (
    "Also: --config FILE.yaml (a YAML config; flags override it), key.sub=value "
    "(dotted overrides, e.g. traffic.n_agents=8; values are YAML), --json (print the summary "
    "as one JSON line)."
)


class UsageError(MarlEditError):
    """The command line is wrong (unknown command or flag, missing value)."""


@dataclasses.dataclass(frozen=True)
class Job:
    """One ``marl-edit`` command, by name: the table imports nothing, and a job's module (with
    torch and the rest of its stack) is imported only when that job runs or shows its --help."""

    module: str
    """The job's module, e.g. ``marl_edit.jobs.stress``."""
    summary: str
    """Its line in ``marl-edit --help``: the first line of the config's docstring (a test keeps
    the two equal)."""
    config_name: str = "Config"
    """The module's frozen config dataclass; its fields become the flags."""
    run_name: str = "run"
    """The module's ``run(cfg) -> dict``: its summary (``--json`` prints it as one line)."""
    report_name: str = "report"
    """The module's ``report(summary) -> str``: the summary as text (printed without --json)."""
    default_config_name: str | None = None
    """The module's path of the YAML file used when ``--config`` is not given (if it exists)."""
    exit_code_name: str | None = None
    """The module's ``exit_code(summary) -> int`` where a job's outcome decides its exit code
    (``replay``: 1 when a scenario does not reproduce); None: 0 after a run."""

    def _attr(self, name: str):
        return getattr(importlib.import_module(self.module), name)

    @property
    def config(self) -> type:
        return self._attr(self.config_name)

    @property
    def run(self) -> Callable[[typing.Any], dict]:
        return self._attr(self.run_name)

    @property
    def report(self) -> Callable[[dict], str]:
        return self._attr(self.report_name)

    def exit_code(self, summary: dict) -> int:
        return 0 if self.exit_code_name is None else int(self._attr(self.exit_code_name)(summary))

    @property
    def default_config(self) -> Path | None:
        return None if self.default_config_name is None else self._attr(self.default_config_name)


JOBS: dict[str, Job] = {
    "simulate": Job(
        "marl_edit.jobs.simulate", "Roll the IDM planner out on generated highway-env scenarios."
    ),
    "data build": Job("marl_edit.jobs.data_build", "Cut recordings into cached window datasets."),
    "pretrain anchors": Job(
        "marl_edit.jobs.pretrain_anchors",
        "Fit k-means anchor prototypes on the futures of a train dataset.",
    ),
    "pretrain plausibility": Job(
        "marl_edit.jobs.pretrain_plausibility",
        "Train the CVAE and/or the autoregressive plausibility model.",
        default_config_name="DEFAULT_CONFIG",
    ),
    "pretrain forecast": Job(
        "marl_edit.jobs.pretrain_forecast",
        "Pretrain the VectorNet encoder on multi-modal motion forecasting.",
        default_config_name="DEFAULT_CONFIG",
    ),
    "pretrain planner-il": Job(
        "marl_edit.jobs.pretrain_planner_il",
        "Train the imitation (behaviour-cloning) planner on the AV's logged futures.",
        default_config_name="DEFAULT_CONFIG",
    ),
    "pretrain planner-ppo": Job(
        "marl_edit.jobs.pretrain_planner_ppo",
        "Train the PPO AV planner (rsl-rl) in our simulator on highway-env scenes.",
        default_config_name="DEFAULT_CONFIG",
    ),
    "play": Job(
        "marl_edit.jobs.play",
        "Play AEC episodes: a random editor edits, then a frozen planner drives the result.",
        default_config_name="DEFAULT_CONFIG",
    ),
    "generate": Job("marl_edit.jobs.generate", "Generate a scenario suite with a trained editor."),
    "replay": Job(
        "marl_edit.jobs.replay",
        "Re-drive suite scenarios and check that the recorded outcomes reproduce.",
        exit_code_name="exit_code",
    ),
    "stress": Job(
        "marl_edit.jobs.stress",
        "Stress-test a planner: the editor's failing scenarios and rates vs the unedited base.",
    ),
    "analyze": Job(
        "marl_edit.jobs.analyze",
        "Classify, attribute and minimise the failures of a suite (marl-edit analyze DIR).",
    ),
    "explain": Job(
        "marl_edit.jobs.analyze",
        "Tell one failure's story: its mode, adversary, necessary and minimal edits, and cost.",
        config_name="ExplainConfig",
        run_name="run_explain",
        report_name="report_explain",
    ),
    "cotrain": Job(
        "marl_edit.jobs.cotrain", "Co-train the editor and the PPO planner in alternating rounds."
    ),
    "eval": Job(
        "marl_edit.jobs.evaluate",
        "Evaluate scenario-search methods on the same bases, planners and rollout budget.",
    ),
    "train": Job(
        "marl_edit.jobs.train",
        "Train the editor with PPO (rsl-rl) against a frozen planner.",
        default_config_name="DEFAULT_CONFIG",
    ),
    "view": Job(
        "marl_edit.jobs.recordings",
        "Open a recording (or a folder's newest) in the Rerun viewer that ships with rerun-sdk.",
        config_name="ViewConfig",
        run_name="run_view",
        report_name="report_view",
    ),
    "recordings summarize": Job(
        "marl_edit.jobs.recordings",
        "Tabulate the recordings of a folder: scenario, episode, outcome, edits, collisions.",
        config_name="SummarizeConfig",
        run_name="run_summarize",
        report_name="report_summarize",
    ),
    "recordings png": Job(
        "marl_edit.jobs.recordings",
        "Draw a recording's final bird's-eye view (lanes, regions, boxes, anchors, drive) as a PNG.",
        config_name="PngConfig",
        run_name="run_png",
        report_name="report_png",
    ),
    "planner eval": Job(
        "marl_edit.jobs.planner_eval",
        "Drive a planner in real highway-env and in our simulator on the same seeds.",
    ),
}
"""Command -> job. Each ``summary`` is typed here (not read from the config's docstring) so
that ``marl-edit --help`` imports no job; ``tests/test_cli.py`` checks that they match."""


# ----------------------------------------------------------------------------- command line
@dataclasses.dataclass
class _Args:
    config: str | None = None
    overrides: list = dataclasses.field(default_factory=list)
    flags: list = dataclasses.field(default_factory=list)
    json: bool = False


def _bool_flags(cls, prefix: str = "") -> set[str]:
    """The value-less flags tyro makes for ``cls``: ``--x`` / ``--no-x`` per bool field."""
    out = {"-h", "--help"}
    for name, tp in typing.get_type_hints(cls).items():
        flag = prefix + name.replace("_", "-")
        if tp is bool:
            head, _, tail = flag.rpartition(".")
            out |= {f"--{flag}", f"--{head + '.' if head else ''}no-{tail}"}
        elif dataclasses.is_dataclass(tp):
            out |= _bool_flags(tp, f"{flag}.")
    return out


def _split(argv: Sequence[str], cls=None) -> _Args:
    """Take ``--config FILE``, ``--json`` and ``key=value`` tokens out; the rest are flags.

    A token right after a flag of ``cls`` that takes a value is that value, never an override
    (``--out run=3`` sets ``out``)."""
    out = _Args()
    bools = _bool_flags(cls) if cls is not None else set()
    it = iter(argv)
    prev = ""
    for tok in it:
        takes_value = prev.startswith("--") and "=" not in prev and prev not in bools
        if tok == "--config":
            out.config = next(it, None)
            if out.config is None or out.config.startswith("-"):
                raise UsageError("--config needs a YAML file")
            tok = ""
        elif tok.startswith("--config="):
            out.config = tok.partition("=")[2]
        elif tok == "--json":  # takes no value: a key=value after it is an override
            out.json = True
            tok = ""
        elif not tok.startswith("-") and OVERRIDE.match(tok) and not takes_value:
            out.overrides.append(parse_override(tok))
        else:
            out.flags.append(tok)
        prev = tok if tok.startswith("-") else ""
    return out


def _match(tokens: Sequence[str]) -> tuple[str | None, list[str]]:
    """The job named by the first one or two tokens (``data build`` or ``data-build``)."""
    for n in (2, 1):
        name = " ".join(tokens[:n]) if len(tokens) >= n else None
        if name is not None and name not in JOBS:
            name = name.replace("-", " ")
        if name in JOBS:
            return name, list(tokens[n:])
    return None, list(tokens)


def _appended_flags(cls) -> dict[str, str]:
    """Flag -> field of the top-level fields collected with ``tyro.conf.UseAppendAction``."""
    import tyro

    out = {}
    for name, tp in typing.get_type_hints(cls, include_extras=True).items():
        meta = typing.get_args(tp)[1:] if typing.get_origin(tp) is typing.Annotated else ()
        if tyro.conf.UseAppendAction in meta:
            flag = next((m.name for m in meta if getattr(m, "name", None)), None) or name
            out["--" + flag.replace("_", "-")] = name
    return out


def _event_message(event) -> str | None:
    """One line for a tyro parse-error event; None lets tyro print its own box."""
    from tyro import _errors as E

    def flag(arg) -> str:
        return "/".join(arg.lowered.name_or_flags) or arg.display_name()

    if isinstance(event, E.InstantiationFailure):
        where = flag(event.argument) if event.argument is not None else None
        return f"{where}: {event.message}" if where else event.message
    if isinstance(event, E.UnrecognizedArgs):
        return f"unrecognized arguments: {' '.join(event.tokens)}"
    if isinstance(event, E.InvalidChoice):
        return (
            f"{flag(event.argument)}: invalid choice {event.value!r}; expected one of "
            f"{', '.join(event.choices)}"
        )
    if isinstance(event, E.BadValue):
        if event.reason == "too_few_values":
            return f"{flag(event.argument)}: missing value"
        return f"{flag(event.argument)}: cannot take the value {event.offending_value!r}"
    if isinstance(event, E.MissingArgs):
        names = ", ".join(a.arg.display_name() for a in event.missing_arguments)
        return f"missing required arguments: {names}"
    return None


def parse_flags(name: str, cls, default, flags: Sequence[str]):
    """``cls`` built by tyro from ``flags`` over ``default`` (None: the dataclass's defaults);
    errors raise :class:`UsageError` naming the flag (``name``: the command, e.g. ``data build``)."""
    import tyro

    prog = f"{PROG} {name}"
    appended = _appended_flags(cls)
    for tok in flags:  # a repeatable flag replaces the file's list instead of extending it
        field = appended.get(tok.partition("=")[0])
        if field is not None and default is not None and getattr(default, field):
            default = dataclasses.replace(default, **{field: ()})

    def hook(event):
        msg = _event_message(event)
        if msg is not None:
            raise UsageError(f"{name}: {msg} (see {prog} --help)")

    doc = (cls.__doc__ or "").strip()
    kwargs = dict(
        args=list(flags),
        default=default,
        prog=prog,
        description=f"{doc}\n\n{COMMON_HELP}",
        config=(tyro.conf.EnumChoicesFromValues,),
    )
    try:
        from tyro._errors import on_parse_error  # private, but the documented hook
    except ImportError:  # pragma: no cover - another tyro: its own (multi-line) messages
        return tyro.cli(cls, **kwargs)
    with on_parse_error(hook):
        return tyro.cli(cls, **kwargs)


def _default_file(job: Job) -> Path | None:
    """The job's default YAML file, if it has one and it exists."""
    path = job.default_config
    return path if path is not None and path.is_file() else None


def resolve(job: Job, args: _Args):
    """The job's config from ``--config`` (or its default file) and the dotted overrides."""
    path = args.config if args.config is not None else _default_file(job)
    return load_config(path, job.config, args.overrides)


def _help_of_defaults(job: Job, args: _Args) -> bool:
    """Is ``--help`` asked with nothing to resolve (no ``--config``, no default file, no
    override)? Then tyro shows the dataclass's own defaults, the same text as over ``Config()``,
    without building one: a config's checks can cost seconds (a planner spec builds the
    planner, and so imports torch)."""
    asks = any(tok in ("-h", "--help") for tok in args.flags)
    return asks and args.config is None and not args.overrides and _default_file(job) is None


# ----------------------------------------------------------------------------- commands
def _usage() -> str:
    width = max(len(n) for n in JOBS) + 2
    lines = [
        f"usage: {PROG} COMMAND [--config FILE.yaml] [key.sub=value ...] [--FLAG VALUE ...] "
        "[--json]",
        "",
        "Finds the driving scenarios in which an autonomous-vehicle planner fails.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}{job.summary}" for name, job in JOBS.items()]
    lines += [
        f"  {'check-config':<{width}}Validate a config of a job and print it resolved: "
        "check-config JOB FILE.yaml",
        "",
        f"'{PROG} COMMAND --help' lists a command's flags. {COMMON_HELP}",
    ]
    return "\n".join(lines)


def cmd_job(name: str, argv: Sequence[str]) -> int:
    job = JOBS[name]
    args = _split(argv, job.config)
    cfg = None if _help_of_defaults(job, args) else resolve(job, args)
    cfg = parse_flags(name, job.config, cfg, args.flags)
    summary = job.run(cfg)
    print(json.dumps(summary) if args.json else job.report(summary))
    return job.exit_code(summary)


def cmd_check_config(argv: Sequence[str]) -> int:
    """``check-config JOB FILE [key=value ...]`` (``check-config FILE``: a simulate config)."""
    if not argv or argv[0] in ("-h", "--help"):
        print(
            f"usage: {PROG} check-config JOB FILE.yaml [key.sub=value ...]\njobs: {', '.join(JOBS)}",
            file=sys.stdout if argv else sys.stderr,
        )
        return 0 if argv else 2
    name, rest = _match(argv)
    if name is None:
        if len(argv) >= 1 and Path(argv[0]).suffix in (".yaml", ".yml"):
            name, rest = "simulate", list(argv)
        else:
            raise UsageError(
                f"check-config: unknown job {argv[0]!r}; expected one of {', '.join(JOBS)}"
            )
    args = _split(rest)
    if args.flags and args.config is None:
        args.config, args.flags = args.flags[0], args.flags[1:]
    if args.config is None:
        raise UsageError(f"check-config {name}: give the config file to check")
    if args.flags:
        raise UsageError(f"check-config {name}: unexpected arguments: {' '.join(args.flags)}")
    cfg = resolve(JOBS[name], args)
    print(json.dumps(to_dict(cfg), indent=2))
    return 0


def _dispatch(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] == "check-config":
        return cmd_check_config(argv[1:])
    name, rest = _match(argv)
    if name is not None:
        return cmd_job(name, rest)
    group = [n for n in JOBS if n.split()[0] == argv[0] and " " in n]
    if group:
        if len(argv) > 1 and argv[1] not in ("-h", "--help"):
            raise UsageError(
                f"{argv[0]}: unknown command {argv[1]!r}; expected one of {', '.join(group)}"
            )
        lines = [f"usage: {PROG} {argv[0]} COMMAND ...", "", "commands:"]
        lines += [f"  {n:<24}{JOBS[n].summary}" for n in group]
        print("\n".join(lines), file=sys.stdout if len(argv) > 1 else sys.stderr)
        return 0 if len(argv) > 1 else 2
    raise UsageError(f"unknown command {argv[0]!r}; see '{PROG} --help'")


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``marl-edit``; returns the exit code (0 ok, 2 an expected failure, 130 interrupted
    by Ctrl-C: what a job finished and saved before it stays, its file in progress is removed)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _dispatch(argv)
    except KeyboardInterrupt:
        _error("interrupted (Ctrl-C); finished outputs are kept")
        return 130
    except SystemExit as e:  # tyro's --help (0) and its own error boxes (2)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    except ConfigError as e:
        _error(f"config error: {e}")
    except MarlEditError as e:
        _error(f"error: {e}")
    except OSError as e:  # a full disk, a folder removed under the job: one line, no traceback
        where = f"{e.filename}: " if e.filename is not None else ""
        _error(f"error: {where}{e.strerror or e}")
    return 2


def _error(message: str) -> None:
    """Print ``message`` as one line on stderr (YAML and tyro messages may span lines)."""
    print(f"{PROG}: {' '.join(message.split())}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
