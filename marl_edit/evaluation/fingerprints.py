"""What an eval cell's numbers depend on (``marl-edit eval`` documents it): the digests of the
package's source and data, the planners' and editors' files, the sets' data and the methods'
configs; a cell whose fingerprint differs is stale and reruns."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from marl_edit.config import to_dict
from marl_edit.evaluation.comparison import (
    AGENT_RANDOM,
    METRICS_VERSION,
    SEARCH_METHODS,
    VERSION,
    ComparisonConfig,
    Context,
    baseline_config,
    resolve_set,
)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def _sha256_files(files, root: Path | None = None) -> str:
    """sha256 over ``files`` in order: each one's name (relative to ``root``) and bytes."""
    h = hashlib.sha256()
    for f in files:
        name = f.relative_to(root).as_posix() if root is not None else f.name
        h.update(name.encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def source_digest() -> str:
    """sha256 over the package's source: every ``marl_edit/**/*.py``, sorted, name and bytes."""
    root = Path(__file__).resolve().parents[1]
    return _sha256_files(sorted(root.rglob("*.py")), root)


def _package_data_digest(per_cell: set[Path]) -> str:
    """sha256 over the package's shipped data (``marl_edit/assets``) but ``per_cell``, the
    weights that count per cell (the planners', the shipped editor's)."""
    root = Path(__file__).resolve().parents[1] / "assets"
    files = sorted(f for f in root.rglob("*") if f.is_file() and f.resolve() not in per_cell)
    return _sha256_files(files, root)


class _Files:
    """sha256 of files' bytes, each read once per run."""

    def __init__(self):
        self._seen: dict[Path, str | None] = {}

    def __call__(self, path: Path | None) -> str | None:
        if path is None:
            return None
        path = Path(path).expanduser().resolve()
        if path not in self._seen:
            self._seen[path] = (
                hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
            )
        return self._seen[path]


def _planner_file(spec: str) -> Path | None:
    """The file a planner spec's behaviour comes from beyond the package's source: the shipped
    weights of ``ppo`` / ``il``, a plug-in's ``file.py`` or its module's file; None for the
    built-ins without weights (``idm``, ``log``: the source digest covers them)."""
    if spec == "ppo":
        from marl_edit.planners.ppo import SHIPPED

        return SHIPPED
    if spec == "il":
        from marl_edit.planners.imitation import SHIPPED_WEIGHTS

        return SHIPPED_WEIGHTS
    where, sep, _ = spec.rpartition(":")
    if not sep or not where:
        return None
    if where.endswith(".py") or "/" in where or "\\" in where:
        return Path(where).expanduser()
    import importlib.util

    try:
        found = importlib.util.find_spec(where)
    except (ImportError, ValueError):
        return None
    return Path(found.origin) if found is not None and found.origin else None


def _set_files(spec: str) -> list[Path]:
    """The data files of a real-data set (a dataset folder's files, a folder's XML files, the
    XML files listed); none for a highway-env world."""
    from marl_edit.env.config import PoolSpec

    out = []
    for p in PoolSpec.parse(resolve_set(spec)).paths:
        path = Path(p).expanduser()
        if path.is_dir() and (path / "manifest.json").is_file():
            from marl_edit.sources.dataset import DATASET_FILES

            out += sorted(path / f for f in DATASET_FILES if (path / f).is_file())
        elif path.is_dir():
            out += sorted(f for f in path.glob("*.xml") if f.is_file())
        elif path.is_file():
            out.append(path)
    return out


def shared_digest(cfg: ComparisonConfig) -> str:
    """What makes two evaluations the same evaluation: n_bases, pool_seed, budget (a folder
    holding a cell of another one is refused)."""
    return _digest(
        {
            "format": VERSION,
            "n_bases": cfg.n_bases,
            "pool_seed": cfg.pool_seed,
            "budget": cfg.budget,
        }
    )


def fingerprints(ctx: Context, keys) -> tuple[str, dict[tuple, tuple[str, dict]]]:
    """(the evaluation's shared digest, cell key -> (fingerprint, dependencies)): everything a
    cell's numbers depend on (module docstring), the source digest computed once."""
    import marl_edit
    from marl_edit.planners.imitation import SHIPPED_WEIGHTS
    from marl_edit.planners.ppo import SHIPPED as PPO_WEIGHTS
    from marl_edit.search.editors import SHIPPED_EDITOR

    cfg = ctx.cfg
    files = _Files()
    per_cell = {PPO_WEIGHTS.resolve(), SHIPPED_WEIGHTS.resolve(), SHIPPED_EDITOR.resolve()}
    common = {
        "format": VERSION,
        "metrics": METRICS_VERSION,
        "package": marl_edit.__version__,
        "source": source_digest(),
        "package_data": _package_data_digest(per_cell),
        "device": cfg.device,
        "env": to_dict(ctx.env_cfg),  # the editor checkpoint's: every method's pools and rules
        "il_model": files(SHIPPED_WEIGHTS),  # L2 of every cell, STRIVE's il proxy
    }
    sets: dict[str, dict] = {}
    out = {}
    for key in keys:
        s, p, m, _ = key
        if s not in sets:
            data = _set_files(s)
            sets[s] = {"name": s, "data": _sha256_files(data) if data else None}
        method: dict = {"name": m}
        if m in ctx.editors:
            method.update(checkpoint=files(ctx.editors[m]), env=to_dict(ctx.env_cfgs[m]))
        elif m == AGENT_RANDOM:
            method["env"] = to_dict(ctx.env_cfgs[m])
        elif m in SEARCH_METHODS:
            method["config"] = to_dict(baseline_config(cfg, s, p, m)[1])
        deps = {
            **common,
            "set": sets[s],
            "planner": {"spec": p, "file": files(_planner_file(p))},
            "method": method,
        }
        out[key] = (_digest(deps), deps)
    return shared_digest(cfg), out


def changed_dependencies(old: dict | None, new: dict) -> list[str]:
    """The dependencies (top-level keys) in which a stale cell's differ from the current."""
    if not isinstance(old, dict):
        return ["format"]
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
