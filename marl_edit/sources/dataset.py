"""Dataset builder: cut recordings into fixed windows, normalise their frames, cache to disk.

A window is ``history_steps + 1 + future_steps`` steps (default 1 s + now + 5 s at 10 Hz) of one
recording. Agent-centric samples put every real vehicle that is observed over the whole window at
index 0 in turn; AV-centric samples keep the recording's agent 0. Each sample is moved to its
ego's frame at "now" (ego at the origin heading +x), keeps the ``max_agents`` agents closest to
the ego and the ``max_lanes`` lanes nearest to it, each lane clipped to its points within
``lane_radius`` (+ one point either side).

On disk a dataset is a folder:

- ``windows.scn.safetensors``: the windows as one :class:`Scenario` batch;
- ``index.safetensors``: per window ``source`` (file index), ``start`` (first step in the
  recording), ``ego`` (agent row in the recording) and ``origin`` (x, y, yaw of the frame);
- ``edges.json``: speed/accel/jerk histogram edges, fitted on the windows of a *train* build;
- ``manifest.json``: format, split, the build parameters, and every source file with its size
  and SHA-256, so an unchanged request is a cache hit.

The split is a property of the files: any source whose path has a ``heldout`` component is
held-out, and a ``train`` build refuses it (``SplitError``), so held-out data can never enter a
training set through this builder.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from marl_edit.scenario import Scenario, ScenarioError
from marl_edit.scenario import io as scenario_io

FORMAT = "marl-edit-dataset"
VERSION = 1


class Split(enum.Enum):
    TRAIN = "train"
    HELDOUT = "heldout"


class Centric(enum.Enum):
    AGENT = "agent"
    """Every fully observed vehicle becomes agent 0 of its own sample."""
    AV = "av"
    """Agent 0 of the recording stays agent 0 (samples where it is fully observed)."""


class SplitError(ScenarioError):
    """A held-out file was offered to a training build (or the reverse)."""


@dataclasses.dataclass(frozen=True)
class WindowConfig:
    """How recordings are cut into samples."""

    history_steps: int = 10
    """Steps before now (1 s at 10 Hz)."""
    future_steps: int = 50
    """Steps after now (5 s)."""
    stride: int = 10
    """Steps between window starts."""
    centric: Centric = Centric.AGENT
    max_agents: int = 32
    """Agents kept per sample (ego included), the closest to the ego at now."""
    max_lanes: int = 32
    """Lanes kept per sample, the nearest to the ego at now."""
    lane_radius: float = 100.0
    """Lane points farther than this from the ego at now are clipped [m]."""
    normalize: bool = True
    """Move each sample to its ego frame at now."""
    min_speed: float = 0.0
    """Skip samples whose ego is slower than this at now [m/s] (0 keeps all)."""

    def __post_init__(self):
        if self.history_steps < 0 or self.future_steps < 1 or self.stride < 1:
            raise ValueError(
                f"WindowConfig: history_steps >= 0, future_steps >= 1 and stride >= 1 required, "
                f"got {self.history_steps}, {self.future_steps}, {self.stride}"
            )
        if self.max_agents < 1 or self.max_lanes < 1 or self.lane_radius <= 0:
            raise ValueError(
                f"WindowConfig: max_agents, max_lanes >= 1 and lane_radius > 0 required, got "
                f"{self.max_agents}, {self.max_lanes}, {self.lane_radius}"
            )

    @property
    def length(self) -> int:
        return self.history_steps + 1 + self.future_steps


def split_of(path: str | os.PathLike) -> Split:
    """HELDOUT if any path component is ``heldout``, else TRAIN."""
    return Split.HELDOUT if "heldout" in Path(path).resolve().parts else Split.TRAIN


# ----------------------------------------------------------------------------- windowing
def _rotate(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Rotate by -yaw: [x', y'] = [c x + s y, -s x + c y]; c, s broadcast over xy[..., 0]."""
    return torch.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


def cut_windows(recording: Scenario, cfg: WindowConfig = WindowConfig()) -> tuple[Scenario, dict]:
    """Cut one recording (B = 1) into samples; returns (windows, index tensors).

    Index: ``start [W]``, ``ego [W]`` (agent row in the recording), ``origin [W, 3]``.
    Returns an empty-batch result (``None``, {}) when no window fits.
    """
    if recording.batch_size != 1:
        raise ScenarioError(
            f"cut_windows: expects one recording (B = 1), got B = {recording.batch_size}"
        )
    rec = recording
    T, W = rec.num_steps, cfg.length
    if T < W:
        return None, {}
    valid = rec.agent_valid[0]  # [N, T]
    starts = torch.arange(0, T - W + 1, cfg.stride, device=rec.device)
    steps = starts[:, None] + torch.arange(W, device=rec.device)  # [S, W]
    full = valid[:, steps].all(-1)  # [N, S]
    vehicle = rec.agent_type[0] <= 3  # car, truck, bus, motorcycle
    if cfg.centric is Centric.AV:
        full[1:] = False
    full = full & vehicle[:, None]
    t_now = cfg.history_steps
    ego_idx, start_idx = full.nonzero(as_tuple=True)  # candidates (agent, start)
    if cfg.min_speed > 0 and ego_idx.numel():
        v_now = rec.agent_speed[0, ego_idx, starts[start_idx] + t_now]
        keep = v_now >= cfg.min_speed
        ego_idx, start_idx = ego_idx[keep], start_idx[keep]
    C = ego_idx.numel()
    if C == 0:
        return None, {}
    t0 = starts[start_idx]  # [C]
    tt = t0[:, None] + torch.arange(W, device=rec.device)  # [C, W]
    now = t0 + t_now
    xy_all = rec.agent_xy[0]  # [N, T, 2]
    ego_now = xy_all[ego_idx, now]  # [C, 2]
    # agents: ego first, then by distance at now (agents absent at now ranked by their closest)
    win_valid = valid[:, tt].permute(1, 0, 2)  # [C, N, W]
    d = (xy_all[:, tt].permute(1, 0, 2, 3) - ego_now[:, None, None]).norm(dim=-1)  # [C, N, W]
    d = torch.where(win_valid, d, torch.full_like(d, torch.inf))
    key = torch.where(win_valid[:, :, t_now], d[:, :, t_now], 1e6 + d.min(-1).values)
    key[torch.arange(C), ego_idx] = -1.0
    n_keep = min(cfg.max_agents, rec.num_agents)
    order = key.argsort(-1)[:, :n_keep]  # [C, K]
    present = torch.isfinite(key.gather(1, order))
    a_xy = xy_all[order[:, :, None], tt[:, None, :]]  # [C, K, W, 2]
    a_yaw = rec.agent_yaw[0][order[:, :, None], tt[:, None, :]]
    a_speed = rec.agent_speed[0][order[:, :, None], tt[:, None, :]]
    a_valid = valid[order[:, :, None], tt[:, None, :]] & present[..., None]
    a_size = rec.agent_size[0][order] * present[..., None]
    a_type = rec.agent_type[0][order]
    ego_yaw = rec.agent_yaw[0, ego_idx, now]
    origin = torch.cat([ego_now, ego_yaw[:, None]], -1)  # [C, 3]

    # lanes: nearest max_lanes to the ego, each clipped to points within lane_radius
    lane_xy, lane_valid = rec.lane_xy[0], rec.lane_valid[0]  # [L, P, 2], [L, P]
    L, P = lane_valid.shape
    dist = (lane_xy[None] - ego_now[:, None, None]).norm(dim=-1)  # [C, L, P]
    dist = torch.where(lane_valid[None], dist, torch.full_like(dist, torch.inf))
    near = dist <= cfg.lane_radius  # [C, L, P]
    lane_key = torch.where(
        near.any(-1), dist.min(-1).values, torch.full_like(dist[..., 0], torch.inf)
    )
    n_lanes = min(cfg.max_lanes, L)
    lane_order = lane_key.argsort(-1)[:, :n_lanes]  # [C, Lk]
    lane_ok = torch.isfinite(lane_key.gather(1, lane_order))
    near_k = near.gather(1, lane_order[..., None].expand(-1, -1, P))  # [C, Lk, P]
    pidx = torch.arange(P, device=rec.device)
    first = torch.where(near_k, pidx, P).min(-1).values
    last = torch.where(near_k, pidx, -1).max(-1).values
    n_pts = lane_valid.sum(-1)[lane_order]  # [C, Lk]
    first = (first - 1).clamp(min=0)
    last = torch.minimum(last + 1, n_pts - 1)
    count = torch.where(lane_ok, last - first + 1, torch.zeros_like(first)).clamp(min=0)
    P2 = max(2, int(count.max()))
    src = (first[..., None] + torch.arange(P2, device=rec.device)).clamp(max=P - 1)  # [C, Lk, P2]
    l_xy = lane_xy[lane_order[..., None], src]  # [C, Lk, P2, 2]
    l_valid = (torch.arange(P2, device=rec.device) < count[..., None]) & lane_ok[..., None]
    # topology remapped to the kept subset (-1 where the neighbour was dropped)
    remap = torch.full((C, L + 1), -1, dtype=torch.long, device=rec.device)
    kept_new = torch.where(lane_ok, torch.arange(n_lanes, device=rec.device).expand(C, -1), -1)
    remap.scatter_(1, lane_order, kept_new)

    def topo(t: torch.Tensor) -> torch.Tensor:  # t [L, ...] old indices -> [C, Lk, ...]
        old = t[lane_order]
        new = remap.gather(1, old.clamp(min=0).reshape(C, -1)).view_as(old)
        return torch.where(old >= 0, new, old)

    l_left = torch.where(lane_ok, topo(rec.lane_left[0]), -1)
    l_right = torch.where(lane_ok, topo(rec.lane_right[0]), -1)
    l_succ = torch.where(lane_ok[..., None], topo(rec.lane_succ[0]), -1)
    l_width = rec.lane_width[0][lane_order] * lane_ok
    l_limit = rec.lane_speed_limit[0][lane_order] * lane_ok

    r_box = rec.region_box[0].expand(C, -1, -1).clone()
    r_valid = rec.region_valid[0].expand(C, -1).clone()
    if cfg.normalize:
        c, s = torch.cos(ego_yaw), torch.sin(ego_yaw)
        a_xy = _rotate(a_xy - ego_now[:, None, None], c[:, None, None], s[:, None, None])
        a_yaw = a_yaw - ego_yaw[:, None, None]
        l_xy = _rotate(l_xy - ego_now[:, None, None], c[:, None, None], s[:, None, None])
        r_xy = _rotate(r_box[..., :2] - ego_now[:, None], c[:, None], s[:, None])
        r_box = torch.cat([r_xy, r_box[..., 2:3] - ego_yaw[:, None, None], r_box[..., 3:]], -1)
        a_yaw = torch.remainder(a_yaw + torch.pi, 2 * torch.pi) - torch.pi
    a_xy = a_xy * a_valid[..., None]
    a_yaw = a_yaw * a_valid
    a_speed = a_speed * a_valid
    l_xy = l_xy * l_valid[..., None]
    src_id = rec.scenario_id[0] if rec.scenario_id else "recording"
    windows = Scenario(
        agent_xy=a_xy,
        agent_yaw=a_yaw,
        agent_speed=a_speed,
        agent_valid=a_valid,
        agent_size=torch.where(present[..., None], a_size, torch.zeros_like(a_size)),
        agent_type=a_type,
        lane_xy=l_xy,
        lane_valid=l_valid,
        lane_width=l_width,
        lane_speed_limit=l_limit,
        lane_left=l_left,
        lane_right=l_right,
        lane_succ=l_succ,
        region_box=r_box * r_valid[..., None],
        region_valid=r_valid,
        dt=rec.dt,
        t_now=t_now,
        scenario_id=tuple(
            f"{src_id}@{int(a)}:{int(b)}"
            for a, b in zip(ego_idx.tolist(), t0.tolist(), strict=True)
        ),
    )
    return windows, {"start": t0, "ego": ego_idx, "origin": origin}


# ----------------------------------------------------------------------------- building
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A built dataset, loaded. ``windows`` is one Scenario batch of W samples."""

    path: Path
    windows: Scenario
    source: torch.Tensor  # [W] index into manifest["sources"]
    start: torch.Tensor  # [W]
    ego: torch.Tensor  # [W]
    origin: torch.Tensor  # [W, 3]
    manifest: dict

    @property
    def split(self) -> Split:
        return Split(self.manifest["split"])

    def __len__(self) -> int:
        return self.windows.batch_size

    def edges(self):
        """Histogram edges stored with a train build (``HistogramEdges``)."""
        from marl_edit.metrics.histogram import HistogramEdges

        path = self.path / "edges.json"
        if not path.is_file():
            raise ScenarioError(
                f"{self.path}: no edges.json (edges are fitted on train builds only)"
            )
        return HistogramEdges.load(path)


def build(
    sources: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    split: Split,
    window: WindowConfig = WindowConfig(),
    loader: str = "commonroad",
    force: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[Dataset, bool]:
    """Build (or reuse) a window dataset from recording files; returns (dataset, cache_hit).

    ``sources``: files or folders (folders contribute their ``*.xml`` files for CommonRoad).
    ``split``: what the dataset is for. A TRAIN build refuses any held-out file; a HELDOUT build
    refuses train files (so evaluation sets stay pure too).
    """
    from marl_edit.config import to_dict

    files = _expand(sources, loader)
    for f in files:
        if split_of(f) is not split:
            raise SplitError(
                f"{f}: is a {split_of(f).value} file and cannot enter a {split.value} dataset"
            )
    out = Path(out)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "split": split.value,
        "loader": loader,
        "window": to_dict(window),
        "sources": [
            {"path": str(f), "size": f.stat().st_size, "sha256": _sha256(f)} for f in files
        ],
    }
    cached = _cached(out, manifest, force, split)
    if cached is not None:
        return cached, True
    cuts = []
    for i, f in enumerate(files):
        cuts.append(cut_windows(_load_recording(f, loader), window))
        if progress is not None:
            progress(i + 1, len(files), f.name)
    return _write(out, manifest, cuts, split, n_sources=len(files)), False


def build_highway(
    out: str | os.PathLike,
    *,
    world: str = "highway",
    n: int = 64,
    seed: int = 0,
    window: WindowConfig = WindowConfig(),
    force: bool = False,
    workers: int = 1,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[Dataset, bool]:
    """The embedded default without real data: windows of highway-env IDM/MOBIL traffic.

    Records ``n`` scenarios of exactly one window each (see ``sources.highway``) and cuts them
    like recordings. A TRAIN dataset (it is simulated traffic, not a held-out log).
    """
    from importlib.metadata import version

    from marl_edit.config import to_dict
    from marl_edit.sources.highway import TrafficConfig, generate

    traffic = TrafficConfig(
        n_agents=window.max_agents,
        history_steps=window.history_steps,
        future_steps=window.future_steps,
    )
    out = Path(out)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "split": Split.TRAIN.value,
        "loader": "highway-env",
        "window": to_dict(window),
        "sources": [
            {
                "path": f"highway-env:{world}:n={n}:seed={seed}",
                "highway_env": version("highway-env"),
                "traffic": to_dict(traffic),
            }
        ],
    }
    cached = _cached(out, manifest, force, Split.TRAIN)
    if cached is not None:
        return cached, True

    def gen_progress(done, total):
        if progress is not None:
            progress(done, total, f"{world} scenario {done}")

    recs = generate(world, n, seed, config=traffic, workers=workers, progress=gen_progress)
    batches = [cut_windows(recs.index(i), window) for i in range(n)]
    return _write(out, manifest, batches, Split.TRAIN, n_sources=1), False


def _cached(out: Path, manifest: dict, force: bool, split: Split) -> Dataset | None:
    old = out / "manifest.json"
    if force or not old.is_file() or not (out / "windows.scn.safetensors").is_file():
        return None
    try:
        previous = json.loads(old.read_text())
    except json.JSONDecodeError:
        return None
    return load(out, split=split) if previous == manifest else None


def _write(out: Path, manifest: dict, cuts: list, split: Split, n_sources: int) -> Dataset:
    """Stack the (windows, index) cuts of each source and write the dataset folder atomically."""
    batches, index = [], {"source": [], "start": [], "ego": [], "origin": []}
    for i, (win, idx) in enumerate(cuts):
        if win is None:
            continue
        batches.append(win)
        index["source"].append(torch.full_like(idx["start"], i))
        for k in ("start", "ego", "origin"):
            index[k].append(idx[k])
    if not batches:
        raise ScenarioError(f"{out}: no window fits in any source")
    windows = Scenario.stack(batches)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    scenario_io.save(windows, tmp / "windows.scn.safetensors")
    save_file(
        {k: torch.cat(v).contiguous() for k, v in index.items()}, str(tmp / "index.safetensors")
    )
    if split is Split.TRAIN:
        from marl_edit.metrics.histogram import fit_kinematics_edges

        edges = fit_kinematics_edges(
            windows.agent_xy,
            windows.agent_valid,
            windows.dt,
            n_bins=50,
            quantile_range=(0.005, 0.995),
            fitted_on=f"{out.name} ({split.value}, {n_sources} sources)",
        )
        edges.save(tmp / "edges.json")
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return load(out, split=split)


def _expand(sources, loader: str) -> list[Path]:
    files: list[Path] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            found = (
                sorted(p.glob("*.xml"))
                if loader == "commonroad"
                else sorted(x for x in p.iterdir() if x.is_dir())
            )
            if not found:
                raise ScenarioError(f"{p}: no recordings found for loader {loader!r}")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise ScenarioError(f"{p}: no such file or folder")
    return sorted(set(files), key=lambda x: str(x))


def _load_recording(path: Path, loader: str) -> Scenario:
    if loader == "commonroad":
        from marl_edit.sources import commonroad

        return commonroad.load(path, ego="longest")
    if loader == "argoverse2":
        from marl_edit.sources import argoverse2

        return argoverse2.load(path)
    raise ScenarioError(f"unknown loader {loader!r}; known: commonroad, argoverse2")


def load(path: str | os.PathLike, *, split: Split | None = None) -> Dataset:
    """Load a built dataset; ``split`` (if given) must match the manifest's."""
    path = Path(path)
    mpath = path / "manifest.json"
    if not mpath.is_file():
        raise ScenarioError(f"{path}: not a dataset folder (no manifest.json)")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise ScenarioError(f"{mpath}: not valid JSON ({e})") from None
    if manifest.get("format") != FORMAT:
        raise ScenarioError(
            f"{mpath}: field 'format' is {manifest.get('format')!r}, expected {FORMAT!r}"
        )
    try:
        got = Split(manifest.get("split"))
    except ValueError:
        raise ScenarioError(f"{mpath}: field 'split' is {manifest.get('split')!r}") from None
    if split is not None and got is not split:
        raise SplitError(f"{path}: is a {got.value} dataset, not {split.value}")
    if got is Split.TRAIN and any(
        split_of(s["path"]) is Split.HELDOUT for s in manifest["sources"]
    ):
        raise SplitError(f"{mpath}: a train dataset lists held-out sources")
    windows = scenario_io.load(path / "windows.scn.safetensors")
    idx = load_file(str(path / "index.safetensors"))
    for k in ("source", "start", "ego", "origin"):
        if k not in idx:
            raise ScenarioError(f"{path / 'index.safetensors'}: field '{k}' is missing")
        if idx[k].shape[0] != windows.batch_size:
            raise ScenarioError(
                f"{path / 'index.safetensors'}: field '{k}' has {idx[k].shape[0]} rows for {windows.batch_size} windows"
            )
    return Dataset(path, windows, idx["source"], idx["start"], idx["ego"], idx["origin"], manifest)
