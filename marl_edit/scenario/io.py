"""Save and load scenarios.

On-disk format (``*.scn.safetensors``): one safetensors file holding every tensor field of
:class:`~marl_edit.scenario.scenario.Scenario` under its field name, plus string metadata:

- ``format`` = ``"marl-edit-scenario"``, ``version`` = ``"2"``;
- ``dt`` (seconds, as a decimal string), ``t_now`` (int);
- ``scenario_id``: a JSON list of strings (may be empty).

Loading checks the metadata and every field, then runs ``validate``; any problem raises
:class:`ScenarioError` naming the file and the field.

Versions: ``"2"`` added ``lane_half_width`` (the lanes' real extent) and ``lane_open`` (lane ends
where the map, not the road, stops). A ``"1"`` file still loads: it has neither field and gets
the constant strips of its ``lane_width``
(:func:`~marl_edit.scenario.scenario.default_half_width`) and closed ends, which is what
version 1 meant.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from marl_edit.files import atomic_safetensors, check_header
from marl_edit.scenario.scenario import FIELDS, Scenario, ScenarioError

FORMAT = "marl-edit-scenario"
VERSION = "2"
READ_VERSIONS = ("1", VERSION)
"""Versions :func:`load` reads."""
ADDED_IN = {"lane_half_width": "2", "lane_open": "2"}
"""Fields absent from older files (defaulted on load)."""


def save(scenario: Scenario, path: str | os.PathLike) -> Path:
    """Write atomically (temp file + rename). Returns the path."""
    path = Path(path)
    scenario.validate()
    tensors = {k: v.detach().cpu().contiguous() for k, v in scenario.tensors().items()}
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "dt": repr(float(scenario.dt)),
        "t_now": str(int(scenario.t_now)),
        "scenario_id": json.dumps(list(scenario.scenario_id)),
    }
    return atomic_safetensors(path, tensors, meta)  # sorted header: the same file every run


def load(path: str | os.PathLike, device: torch.device | str = "cpu") -> Scenario:
    """Read a scenario file written by :func:`save`."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: no such scenario file")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError) as e:
        raise ScenarioError(f"{path}: not a readable safetensors scenario file ({e})") from None
    check_header(meta, FORMAT, READ_VERSIONS, f"{path} (metadata)", ScenarioError)
    version = meta["version"]
    try:
        dt = float(meta["dt"])
    except (KeyError, ValueError):
        raise ScenarioError(
            f"{path}: metadata field 'dt' is {meta.get('dt')!r}, expected a number"
        ) from None
    try:
        t_now = int(meta["t_now"])
    except (KeyError, ValueError):
        raise ScenarioError(
            f"{path}: metadata field 't_now' is {meta.get('t_now')!r}, expected an int"
        ) from None
    try:
        ids = json.loads(meta.get("scenario_id", "[]"))
        if not (isinstance(ids, list) and all(isinstance(i, str) for i in ids)):
            raise ValueError
    except ValueError:
        raise ScenarioError(
            f"{path}: metadata field 'scenario_id' is {meta.get('scenario_id')!r}, expected a JSON list of strings"
        ) from None
    wanted = [k for k in FIELDS if int(ADDED_IN.get(k, "1")) <= int(version)]
    missing = [k for k in wanted if k not in tensors]
    if missing:
        raise ScenarioError(f"{path}: field '{missing[0]}' is missing (version {version})")
    extra = sorted(set(tensors) - set(wanted))
    if extra:
        raise ScenarioError(f"{path}: unknown field '{extra[0]}' (version {version})")
    scenario = Scenario(
        **{k: tensors[k] for k in wanted}, dt=dt, t_now=t_now, scenario_id=tuple(ids)
    )
    return scenario.validate(source=str(path))
