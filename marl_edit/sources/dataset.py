"""Dataset builder: cut recordings into fixed windows, normalise their frames, cache to disk.

A window is ``history_steps + 1 + future_steps`` steps (default 1 s + now + 5 s at 10 Hz) of one
recording. Agent-centric samples put every real vehicle that is observed over the whole window at
index 0 in turn; AV-centric samples keep the recording's agent 0. Each sample is moved to its
ego's frame at "now" (ego at the origin heading +x), keeps the ``max_agents`` agents closest to
the ego and every lane within reach of it (``WindowConfig.reach_margin``: what the ego can
drive to within the horizon at its speed; at most ``max_lanes``, the nearest, the index counts
the rest), each clipped to its segments within reach. Successor and neighbour links between
kept lanes survive (remapped); a lane end whose continuation was cut off is marked open
(``Scenario.lane_open``).

On disk a dataset is a folder:

- ``windows.scn.safetensors``: the windows as one :class:`Scenario` batch;
- ``index.safetensors``: per window ``source`` (file index), ``start`` (first step in the
  recording), ``ego`` (agent row in the recording) and ``origin`` (x, y, yaw of the frame);
- ``edges.json``: speed/accel/jerk histogram edges, fitted on the windows of a *train* build;
- ``manifest.json``: format, split, the build parameters, and every source file with its size
  and SHA-256, so an unchanged request is a cache hit.

The split is a property of the files: any source whose path has a ``heldout`` component is
held-out, and a ``train`` build refuses it (``SplitError``), so held-out data can never enter a
training set through this builder. The content is checked too: a ``train`` build also refuses
any file whose SHA-256 is one of the NGSIM ``heldout/`` files listed in
``marl_edit/assets/heldout_sha256.json`` (written by ``python tools/heldout_hashes.py``), so a
held-out file copied or renamed elsewhere is still refused.

The output folder
-----------------
A build deletes nothing it did not create. It writes into a fresh, uniquely named temporary
folder beside ``out`` (:func:`marl_edit.files.fresh_dir`) and then, by rename:

- ``out`` does not exist, or is an empty folder: the new build takes its place;
- ``out`` is a dataset folder of this module (a ``manifest.json`` with this format, and nothing
  but the files listed in :data:`DATASET_FILES`): the old folder is renamed aside to a fresh name,
  the new one renamed in, then the old one deleted;
- anything else is refused with :class:`OutputFolderError` before any work is done: a file, a
  non-empty folder that is not one of our datasets, or a folder that is (or contains) one of the
  inputs, whatever ``..`` or symbolic links the path holds.

An interrupted build (an exception, Ctrl-C) removes its temporary folder and leaves ``out`` as it
was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from safetensors.torch import load_file

from marl_edit import files as project_files
from marl_edit.config.fields import check_int, check_number
from marl_edit.geometry import rotate, wrap_angle
from marl_edit.scenario import Scenario, ScenarioError
from marl_edit.scenario import io as scenario_io

FORMAT = "marl-edit-dataset"
VERSION = 4
"""4: CommonRoad lanelets joined into lanes along unique successor links.
3: lanes ordered by distance to the ego's logged path for the ``max_lanes`` cap.
2: windows carry ``lane_half_width`` / ``lane_open`` (the lanes' real extent, open ends),
keep every lane within reach, and the index ``lanes_dropped``; a version-1 cache is rebuilt."""
DATASET_FILES = frozenset(
    {"manifest.json", "windows.scn.safetensors", "index.safetensors", "edges.json"}
)
"""Every file a build writes into a dataset folder; a folder holding anything else is not ours."""
HELDOUT_HASHES = Path(__file__).resolve().parents[1] / "assets" / "heldout_sha256.json"
"""SHA-256 of every NGSIM ``heldout/`` file (written by ``python tools/heldout_hashes.py``)."""
HELDOUT_HASHES_FORMAT = "marl-edit-heldout-sha256"
HELDOUT_HASHES_VERSION = 1


INDEX_FIELDS = ("source", "start", "ego", "origin", "lanes_dropped")
PATH_STRIDE = 5
"""Steps between the ego's logged positions that order the lanes for the ``max_lanes`` cap."""
"""Per-window tensors of ``index.safetensors``."""


class Split(enum.Enum):
    TRAIN = "train"
    HELDOUT = "heldout"


class Centric(enum.Enum):
    AGENT = "agent"
    """Every fully observed vehicle becomes agent 0 of its own sample."""
    AV = "av"
    """Agent 0 of the recording stays agent 0 (samples where it is fully observed)."""


class DatasetError(ScenarioError):
    """A dataset cannot be built or loaded; the message names the file or folder."""


class SplitError(DatasetError):
    """A held-out file was offered to a training build (or the reverse)."""


class OutputFolderError(DatasetError):
    """A build's ``out`` is not a place it may write (a file, someone else's folder, an input)."""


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
    max_lanes: int = 64
    """Cap on the lanes kept per sample: of the lanes within reach (see ``reach_margin``) the
    nearest to the ego at now; the index records how many a window dropped (``lanes_dropped``)."""
    lane_radius: float = 100.0
    """Smallest reach [m]: lanes with a point within this of the ego at now are kept, and their
    points beyond it clipped (the reach grows with the ego's speed, see ``reach_margin``)."""
    reach_margin: float = 30.0
    """The reach is max(lane_radius, v_now * future time + reach_margin) [m]: every lane the
    ego can get to within the horizon at its speed now (path length >= straight distance, so
    the ball holds every lane reachable along successors and neighbours), plus a margin for
    speeding up and for the box."""
    normalize: bool = True
    """Move each sample to its ego frame at now."""
    min_speed: float = 0.0
    """Skip samples whose ego is slower than this at now [m/s] (0 keeps all)."""

    def __post_init__(self):
        for name in ("history_steps", "future_steps", "stride", "max_agents", "max_lanes"):
            check_int(f"WindowConfig.{name}", getattr(self, name), int(name != "history_steps"))
        check_number("WindowConfig.lane_radius", self.lane_radius, low=0.0)
        check_number("WindowConfig.reach_margin", self.reach_margin, low=0.0, strict=False)
        check_number("WindowConfig.min_speed", self.min_speed, low=0.0, strict=False)
        if not isinstance(self.centric, Centric):
            raise ValueError(f"WindowConfig.centric must be a Centric, got {self.centric!r}")
        if not isinstance(self.normalize, bool):
            raise ValueError(f"WindowConfig.normalize must be a bool, got {self.normalize!r}")

    @property
    def length(self) -> int:
        return self.history_steps + 1 + self.future_steps


def split_of(path: str | os.PathLike) -> Split:
    """HELDOUT if any path component is ``heldout``, else TRAIN."""
    return Split.HELDOUT if "heldout" in Path(path).resolve().parts else Split.TRAIN


# ----------------------------------------------------------------------------- windowing
def _segment_distance(lane_xy: torch.Tensor, lane_valid: torch.Tensor, xy: torch.Tensor):
    """Distance from each point to each lane segment (inf on padding; one-point lanes: to the
    point). d = |p - (a + clamp((p - a) . (b - a) / |b - a|^2, 0, 1) (b - a))|.
    lane_xy [L, P, 2], lane_valid [L, P], xy [C, 2] -> [C, L, max(P - 1, 1)]."""
    if lane_xy.shape[1] < 2:
        d = (lane_xy[None] - xy[:, None, None]).norm(dim=-1)
        return torch.where(lane_valid[None], d, torch.full_like(d, torch.inf))
    a, b = lane_xy[:, :-1], lane_xy[:, 1:]  # [L, Q, 2]
    ab = b - a
    rel = xy[:, None, None] - a[None]  # [C, L, Q, 2]
    u = (rel * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)
    d = (rel - u.clamp(0, 1)[..., None] * ab).norm(dim=-1)
    ok = lane_valid[:, :-1] & lane_valid[:, 1:]
    return torch.where(ok[None], d, torch.full_like(d, torch.inf))


def cut_windows(recording: Scenario, cfg: WindowConfig = WindowConfig()) -> tuple[Scenario, dict]:
    """Cut one recording (B = 1) into samples; returns (windows, index tensors).

    Index: ``start [W]``, ``ego [W]`` (agent row in the recording), ``origin [W, 3]``,
    ``lanes_dropped [W]`` (lanes within reach left out by ``max_lanes``; 0 when none).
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

    # lanes: every lane within reach of the ego (at most max_lanes, the nearest), each clipped
    # to its points within reach
    lane_xy, lane_valid = rec.lane_xy[0], rec.lane_valid[0]  # [L, P, 2], [L, P]
    L, P = lane_valid.shape
    v_now = rec.agent_speed[0, ego_idx, now].abs()
    reach = torch.clamp(v_now * (cfg.future_steps * rec.dt) + cfg.reach_margin, min=cfg.lane_radius)
    dist = _segment_distance(lane_xy, lane_valid, ego_now)  # [C, L, P - 1]
    near_seg = dist <= reach[:, None, None]
    # a point is kept if a segment next to it is within reach (single-point lanes: the point)
    near = torch.zeros(C, L, P, dtype=torch.bool, device=rec.device)
    if P > 1:
        near[..., :-1] |= near_seg
        near[..., 1:] |= near_seg
    else:
        near = dist <= reach[:, None, None]
    in_reach = near.any(-1)
    # Order (for the max_lanes cap) by the distance to the ego's logged path from now to the
    # end of the window, sampled every PATH_STRIDE steps: the lanes it drives on come before the
    # ones it only passes near now.
    path_key = dist.min(-1).values  # [C, L]: from the ego now
    valid_all = rec.agent_valid[0]
    for k in range(PATH_STRIDE, cfg.future_steps + 1, PATH_STRIDE):
        tk = (now + k).clamp(max=T - 1)
        dk = _segment_distance(lane_xy, lane_valid, xy_all[ego_idx, tk]).min(-1).values
        ok = valid_all[ego_idx, tk][:, None]
        path_key = torch.where(ok, torch.minimum(path_key, dk), path_key)
    lane_key = torch.where(in_reach, path_key, torch.full_like(path_key, torch.inf))
    n_reach = in_reach.sum(-1)  # [C]
    n_lanes = max(1, min(cfg.max_lanes, int(n_reach.max())))
    lanes_dropped = (n_reach - n_lanes).clamp(min=0)
    lane_order = lane_key.argsort(-1)[:, :n_lanes]  # [C, Lk]
    lane_ok = torch.isfinite(lane_key.gather(1, lane_order))
    near_k = near.gather(1, lane_order[..., None].expand(-1, -1, P))  # [C, Lk, P]
    pidx = torch.arange(P, device=rec.device)
    first = torch.where(near_k, pidx, P).min(-1).values
    last = torch.where(near_k, pidx, -1).max(-1).values
    n_pts = lane_valid.sum(-1)[lane_order]  # [C, Lk]
    count = torch.where(lane_ok, last - first + 1, torch.zeros_like(first)).clamp(min=0)
    P2 = max(2, int(count.max()))
    src = (first[..., None] + torch.arange(P2, device=rec.device)).clamp(max=P - 1)  # [C, Lk, P2]
    l_xy = lane_xy[lane_order[..., None], src]  # [C, Lk, P2, 2]
    l_valid = (torch.arange(P2, device=rec.device) < count[..., None]) & lane_ok[..., None]
    l_half = rec.lane_half_width[0][lane_order[..., None], src] * l_valid[..., None]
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
    # open ends: the window's map stops where the lane goes on (clipped points, or the lanes it
    # leads to / comes from dropped), or where the recording's map already stopped
    rec_succ = rec.lane_succ[0]
    had_pred = torch.zeros(L + 1, dtype=torch.bool, device=rec.device)
    had_pred[torch.where(rec_succ >= 0, rec_succ, L).reshape(-1)] = True
    has_pred = torch.zeros(C, n_lanes + 1, dtype=torch.bool, device=rec.device)
    has_pred.scatter_(1, torch.where(l_succ >= 0, l_succ, n_lanes).reshape(C, -1), True)
    lost_pred = had_pred[lane_order] & ~has_pred[:, :n_lanes]
    lost_succ = (rec_succ[lane_order] >= 0).any(-1) & ~(l_succ >= 0).any(-1)
    rec_open = rec.lane_open[0][lane_order]  # [C, Lk, 2]
    l_open = (
        torch.stack(
            [
                rec_open[..., 0] | (first > 0) | lost_pred,
                rec_open[..., 1] | (last < n_pts - 1) | lost_succ,
            ],
            -1,
        )
        & lane_ok[..., None]
    )
    l_width = rec.lane_width[0][lane_order] * lane_ok
    l_limit = rec.lane_speed_limit[0][lane_order] * lane_ok

    r_box = rec.region_box[0].expand(C, -1, -1).clone()
    r_valid = rec.region_valid[0].expand(C, -1).clone()
    if cfg.normalize:
        c, s = torch.cos(ego_yaw), torch.sin(ego_yaw)
        a_xy = rotate(a_xy - ego_now[:, None, None], c[:, None, None], s[:, None, None])
        a_yaw = a_yaw - ego_yaw[:, None, None]
        l_xy = rotate(l_xy - ego_now[:, None, None], c[:, None, None], s[:, None, None])
        r_xy = rotate(r_box[..., :2] - ego_now[:, None], c[:, None], s[:, None])
        r_box = torch.cat([r_xy, r_box[..., 2:3] - ego_yaw[:, None, None], r_box[..., 3:]], -1)
        a_yaw = wrap_angle(a_yaw)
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
        lane_half_width=l_half,  # rotations and shifts leave distances as they are
        lane_open=l_open,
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
    index = {"start": t0, "ego": ego_idx, "origin": origin, "lanes_dropped": lanes_dropped}
    return windows, index


# ----------------------------------------------------------------------------- building
LOADERS = ("commonroad", "argoverse2")
"""Recording loaders :func:`build` knows."""


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, as hex (the hash the manifest and the held-out list record)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _source_entry(path: Path) -> dict:
    """Manifest entry of one source: path, size [bytes] and SHA-256.

    A folder source (an AV2 scenario) gets the total size of its files and the SHA-256 of one
    line per file in sorted order: its relative path, a NUL byte, its SHA-256, a newline.
    """
    try:
        if path.is_dir():
            parts = sorted(q for q in path.rglob("*") if q.is_file())
            h = hashlib.sha256()
            for q in parts:
                h.update(f"{q.relative_to(path).as_posix()}\0{sha256_file(q)}\n".encode())
            return {
                "path": str(path),
                "size": sum(q.stat().st_size for q in parts),
                "sha256": h.hexdigest(),
            }
        return {"path": str(path), "size": path.stat().st_size, "sha256": sha256_file(path)}
    except OSError as e:
        raise DatasetError(f"{path}: cannot read source ({e.strerror or e})") from None


@functools.cache
def heldout_hashes() -> dict[str, str]:
    """SHA-256 -> file name of every NGSIM ``heldout/`` file, from :data:`HELDOUT_HASHES`."""
    try:
        data = json.loads(HELDOUT_HASHES.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise project_files.FileFormatError(
            f"{HELDOUT_HASHES}: cannot read the held-out hash list ({e}); regenerate it with "
            "'python tools/heldout_hashes.py'"
        ) from None
    project_files.check_header(data, HELDOUT_HASHES_FORMAT, HELDOUT_HASHES_VERSION, HELDOUT_HASHES)
    hashes = data.get("files")
    if not isinstance(hashes, dict) or not all(
        isinstance(v, str) and len(v) == 64 for v in hashes.values()
    ):
        raise project_files.FileFormatError(
            f"{HELDOUT_HASHES}: field 'files' must map file names to SHA-256 hex strings"
        )
    return {sha: name for name, sha in hashes.items()}


def _check_split(files: Sequence[Path], split: Split) -> None:
    """Refuse files of the other split by path (a ``heldout`` component marks held-out)."""
    for f in files:
        if split_of(f) is not split:
            raise SplitError(
                f"{f}: is a {split_of(f).value} file and cannot enter a {split.value} dataset"
            )


def _check_heldout_content(entries: Sequence[dict]) -> None:
    """Refuse, for a train build, any source whose SHA-256 is a held-out file's."""
    known = heldout_hashes()
    for e in entries:
        if e["sha256"] in known:
            raise SplitError(
                f"{e['path']}: has the content of the held-out file {known[e['sha256']]} "
                f"(SHA-256 {e['sha256'][:16]}...) and cannot enter a train dataset"
            )


@dataclasses.dataclass(frozen=True)
class _Out:
    """A checked output folder: the path as given, resolved, and what is there now."""

    given: Path
    target: Path
    state: str
    """``"absent"``, ``"empty"`` (an empty folder) or ``"dataset"`` (one of our builds)."""


def _check_out(out: str | os.PathLike, inputs: Sequence[str | os.PathLike]) -> _Out:
    """Check that a build may write ``out``; see "The output folder" in the module docstring."""
    given = Path(out)
    target = given.resolve()
    why = f"{given}: refusing to build a dataset here"
    for inp in inputs:
        r = Path(inp).resolve()
        if r == target or target in r.parents:
            rel = "is" if r == target else "contains"
            raise OutputFolderError(f"{why}: the folder {rel} the input {inp}")
    if target.parent == target:
        raise OutputFolderError(f"{why}: it is the file-system root")
    if not os.path.lexists(target):
        return _Out(given, target, "absent")
    if not target.is_dir():
        raise OutputFolderError(f"{why}: it is a file, not a folder")
    try:
        entries = sorted(os.listdir(target))
    except OSError as e:
        raise OutputFolderError(f"{why}: cannot list the folder ({e.strerror or e})") from None
    if not entries:
        return _Out(given, target, "empty")

    def preview(names: list[str]) -> str:
        return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")

    if "manifest.json" not in entries:
        raise OutputFolderError(
            f"{why}: a non-empty folder that is not a dataset (no manifest.json; it holds "
            f"{preview(entries)})"
        )
    mpath = target / "manifest.json"
    try:
        data = json.loads(mpath.read_text())
        project_files.check_header(
            data, FORMAT, range(1, VERSION + 1), given / "manifest.json", error=OutputFolderError
        )
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, OutputFolderError) as e:
        raise OutputFolderError(f"{why}: manifest.json is not a {FORMAT} manifest ({e})") from None
    extra = [e for e in entries if e not in DATASET_FILES]
    if extra:
        raise OutputFolderError(
            f"{why}: the dataset folder also holds entries a build did not write: {preview(extra)}"
        )
    return _Out(given, target, "dataset")


def _install(tmp: Path, out: _Out, inputs: Sequence[str | os.PathLike]) -> None:
    """Move the finished build ``tmp`` to ``out`` (re-checked: it may have changed meanwhile)."""
    now = _check_out(out.given, inputs)
    if now.state != "dataset":
        os.replace(tmp, now.target)  # absent, or an empty folder that rename replaces
        return
    aside = project_files.fresh_dir(now.target)
    os.replace(now.target, aside)  # onto the empty fresh folder
    try:
        os.replace(tmp, now.target)
    except BaseException:
        os.replace(aside, now.target)
        raise
    shutil.rmtree(aside, ignore_errors=True)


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
    lanes_dropped: torch.Tensor | None = None
    """[W] lanes within reach that ``max_lanes`` left out of each window."""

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
            raise DatasetError(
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

    ``sources``: files or folders (folders contribute their ``*.xml`` files for CommonRoad, their
    scenario sub-folders for Argoverse 2). ``split``: what the dataset is for. A TRAIN build
    refuses any held-out file, by path or by content; a HELDOUT build refuses train files by
    path (so evaluation sets stay pure too). ``out``: see "The output folder" in the module
    docstring; it is checked before any file is read. ``progress(done, total, name)`` is called
    after each source; an exception raised there aborts the build and leaves ``out`` as it was.
    """
    from marl_edit.config import to_dict

    if not isinstance(split, Split):
        raise DatasetError(f"build: split must be a Split, got {split!r}")
    if loader not in LOADERS:
        raise DatasetError(f"unknown loader {loader!r}; known: {', '.join(LOADERS)}")
    if isinstance(sources, str | os.PathLike):
        sources = [sources]
    files = _expand(sources, loader)
    _check_split(files, split)
    dest = _check_out(out, [*sources, *files])
    entries = [_source_entry(f) for f in files]
    if split is Split.TRAIN:
        _check_heldout_content(entries)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "split": split.value,
        "loader": loader,
        "window": to_dict(window),
        "sources": entries,
    }
    cached = _cached(dest, manifest, force, split)
    if cached is not None:
        return cached, True
    cuts = []
    for i, f in enumerate(files):
        cuts.append(cut_windows(_load_recording(f, loader), window))
        if progress is not None:
            progress(i + 1, len(files), f.name)
    return _write(dest, [*sources, *files], manifest, cuts, split, n_sources=len(files)), False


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
    like recordings. A TRAIN dataset (it is simulated traffic, not a held-out log). ``out`` is
    handled as in :func:`build`.
    """
    from importlib.metadata import version

    from marl_edit.config import to_dict
    from marl_edit.sources.highway import WORLDS, TrafficConfig, generate

    if world not in WORLDS:
        raise DatasetError(f"unknown world {world!r}; known worlds: {', '.join(WORLDS)}")
    for name, v, low in (("n", n, 1), ("seed", seed, 0), ("workers", workers, 1)):
        check_int(f"build_highway: {name}", v, low, DatasetError)
    dest = _check_out(out, [])
    traffic = TrafficConfig(
        n_agents=window.max_agents,
        history_steps=window.history_steps,
        future_steps=window.future_steps,
    )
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
    cached = _cached(dest, manifest, force, Split.TRAIN)
    if cached is not None:
        return cached, True

    def gen_progress(done, total):
        if progress is not None:
            progress(done, total, f"{world} scenario {done}")

    recs = generate(world, n, seed, config=traffic, workers=workers, progress=gen_progress)
    batches = [cut_windows(recs.index(i), window) for i in range(n)]
    return _write(dest, [], manifest, batches, Split.TRAIN, n_sources=1), False


def _cached(out: _Out, manifest: dict, force: bool, split: Split) -> Dataset | None:
    """The dataset at ``out`` if it was built from exactly ``manifest`` and loads; else None."""
    if force or out.state != "dataset":
        return None
    try:
        previous = json.loads((out.target / "manifest.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if previous != manifest:
        return None
    try:
        return load(out.given, split=split)
    except ScenarioError:  # a damaged folder of ours (a missing or corrupt file): rebuild it
        return None


def _write(
    out: _Out, inputs: Sequence, manifest: dict, cuts: list, split: Split, n_sources: int
) -> Dataset:
    """Stack the (windows, index) cuts of each source, write them into a fresh temporary folder
    and move it to ``out``. On any exception the temporary folder is removed."""
    batches, index = [], {k: [] for k in INDEX_FIELDS}
    for i, (win, idx) in enumerate(cuts):
        if win is None:
            continue
        batches.append(win)
        index["source"].append(torch.full_like(idx["start"], i))
        for k in INDEX_FIELDS[1:]:
            index[k].append(idx[k])
    if not batches:
        raise DatasetError(f"{out.given}: no window fits in any source")
    windows = Scenario.stack(batches)
    try:
        tmp = project_files.fresh_dir(out.target)
    except OSError as e:
        raise OutputFolderError(
            f"{out.given}: cannot create a build folder beside it ({e.strerror or e})"
        ) from None
    try:
        scenario_io.save(windows, tmp / "windows.scn.safetensors")
        (tmp / "index.safetensors").write_bytes(
            project_files.safetensors_bytes(
                {k: torch.cat(v).contiguous() for k, v in index.items()}
            )
        )
        if split is Split.TRAIN:
            from marl_edit.metrics.histogram import fit_motion_edges

            edges = fit_motion_edges(
                windows.agent_xy,
                windows.agent_valid,
                windows.dt,
                n_bins=50,
                quantile_range=(0.005, 0.995),
                fitted_on=f"{out.target.name} ({split.value}, {n_sources} sources)",
            )
            edges.save(tmp / "edges.json")
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        _install(tmp, out, inputs)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(tmp)
        raise
    return load(out.given, split=split)


def _is_av2_scenario(folder: Path) -> bool:
    return (folder / f"scenario_{folder.name}.parquet").is_file()


def _expand(sources, loader: str) -> list[Path]:
    files: list[Path] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            if loader == "commonroad":
                found = sorted(x for x in p.glob("*.xml") if x.is_file())
            elif _is_av2_scenario(p):
                found = [p]
            else:
                found = sorted(x for x in p.iterdir() if x.is_dir())
            if not found:
                raise DatasetError(f"{p}: no recordings found for loader {loader!r}")
            files.extend(found)
        elif p.is_file():
            if loader == "argoverse2":
                raise DatasetError(
                    f"{p}: is a file; the argoverse2 loader takes scenario folders "
                    "(<split>/<scenario_id>/) or a split folder"
                )
            files.append(p)
        elif os.path.lexists(p):
            raise DatasetError(f"{p}: not a regular file or folder")
        else:
            raise DatasetError(f"{p}: no such file or folder")
    return sorted(set(files), key=lambda x: str(x))


def _load_recording(path: Path, loader: str) -> Scenario:
    if loader == "commonroad":
        from marl_edit.sources import commonroad

        return commonroad.load(path, ego="longest")
    if loader == "argoverse2":
        from marl_edit.sources import argoverse2

        return argoverse2.load(path)
    raise DatasetError(f"unknown loader {loader!r}; known: {', '.join(LOADERS)}")


def load(path: str | os.PathLike, *, split: Split | None = None) -> Dataset:
    """Load a built dataset; ``split`` (if given) must match the manifest's.

    A train dataset whose manifest lists a held-out source (by path, or by a SHA-256 of the
    held-out list) is refused with :class:`SplitError`.
    """
    path = Path(path)
    mpath = path / "manifest.json"
    if not path.is_dir():
        raise DatasetError(f"{path}: not a dataset folder (no such folder)")
    if not mpath.is_file():
        raise DatasetError(f"{path}: not a dataset folder (no manifest.json)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{mpath}: not valid JSON ({e})") from None
    project_files.check_header(manifest, FORMAT, VERSION, mpath, error=DatasetError)
    try:
        got = Split(manifest.get("split"))
    except ValueError:
        raise DatasetError(f"{mpath}: field 'split' is {manifest.get('split')!r}") from None
    sources = manifest.get("sources")
    if not isinstance(sources, list) or not all(
        isinstance(s, dict) and isinstance(s.get("path"), str) for s in sources
    ):
        raise DatasetError(f"{mpath}: field 'sources' must be a list of {{'path': ...}} entries")
    if split is not None and got is not split:
        raise SplitError(f"{path}: is a {got.value} dataset, not {split.value}")
    if got is Split.TRAIN:
        known = heldout_hashes()
        if any(
            split_of(s["path"]) is Split.HELDOUT or str(s.get("sha256")) in known for s in sources
        ):
            raise SplitError(f"{mpath}: a train dataset lists held-out sources")
    windows = scenario_io.load(path / "windows.scn.safetensors")
    ipath = path / "index.safetensors"
    if not ipath.is_file():
        raise DatasetError(f"{ipath}: no such index file")
    try:
        idx = load_file(str(ipath))
    except Exception as e:  # noqa: BLE001 - safetensors raises its own and OS errors
        raise DatasetError(f"{ipath}: not a readable safetensors file ({e})") from None
    for k in INDEX_FIELDS:
        if k not in idx:
            raise DatasetError(f"{ipath}: field '{k}' is missing")
        want_float = k == "origin"  # the window's frame [x, y, yaw]; the rest are indices
        if idx[k].is_floating_point() != want_float or idx[k].dim() != (2 if want_float else 1):
            raise DatasetError(
                f"{ipath}: field '{k}' is a {idx[k].dtype} tensor of shape {tuple(idx[k].shape)}, "
                f"expected {'float [W, 3]' if want_float else 'int [W]'}"
            )
        if want_float and not bool(torch.isfinite(idx[k]).all()):
            raise DatasetError(f"{ipath}: field '{k}' holds a NaN or inf")
        if idx[k].shape[0] != windows.batch_size:
            raise DatasetError(
                f"{ipath}: field '{k}' has {idx[k].shape[0]} rows for {windows.batch_size} windows"
            )
    return Dataset(
        path,
        windows,
        idx["source"],
        idx["start"],
        idx["ego"],
        idx["origin"],
        manifest,
        idx["lanes_dropped"],
    )
