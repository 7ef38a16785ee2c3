"""Fixed-edge histograms and the Jensen-Shannon divergence of speed / accel / jerk.

The realism metric of the paper compares the distribution of a kinematic quantity in generated
scenarios with the one in real data: JSD(P_real || P_gen) of two histograms over the *same* fixed
bin edges. The edges are fitted once, on the training split of the real data only, saved as JSON
and reused for every method and every evaluation split, so numbers in one table are comparable.
Fitting edges on the evaluation data (or on the generated data) is the caller's mistake to avoid;
nothing here can detect it, but :class:`HistogramEdges` records a free-text ``fitted_on``
provenance string that the caller should fill.

Out-of-range values are clamped into the end bins: a value below ``edges[0]`` counts in bin 0, a
value above ``edges[-1]`` in the last bin. So every valid sample is counted, and a generator that
produces implausible extremes piles mass in the end bins (which the JSD sees) rather than vanishing.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from marl_edit.errors import MarlEditError
from marl_edit.files import atomic_text, check_header
from marl_edit.geometry.motion import QUANTITIES, Motion, smoothed_motion
from marl_edit.metrics.registry import register

N_BINS = 50
"""Default number of bins per quantity."""
QUANTILE_RANGE = (0.005, 0.995)
"""Default quantiles of the training data spanned by the edges (trims the 1 % most extreme)."""
FORMAT = "marl_edit.histogram_edges"
VERSION = 1


class HistogramEdgesError(MarlEditError):
    """Malformed histogram-edges JSON; the message names the file (if any) and the field."""


# ----------------------------------------------------------------------------- edges
def fit_edges(
    values: torch.Tensor,
    valid: torch.Tensor,
    n_bins: int = N_BINS,
    quantile_range: tuple[float, float] = QUANTILE_RANGE,
) -> torch.Tensor:
    """Equal-width edges spanning the given quantiles of the valid values.

    edges_i = lo + i * (hi - lo) / n_bins, i = 0..n_bins, lo/hi = quantiles of valid values.
    Fit on training data only (see the module docstring). If lo == hi (constant data) the range is
    widened to lo -+ max(1e-3, 1e-3 * |lo|).

    Args:
        values: any shape. valid: same shape, bool.
    Returns:
        Edges, strictly increasing, float64. Shape: [n_bins + 1].
    """
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    q_lo, q_hi = quantile_range
    if not 0.0 <= q_lo < q_hi <= 1.0:
        raise ValueError(f"quantile_range must satisfy 0 <= lo < hi <= 1, got {quantile_range}")
    if values.shape != valid.shape:
        raise ValueError(f"values {tuple(values.shape)} and valid {tuple(valid.shape)} differ")
    x = values[valid.to(torch.bool)].detach().to("cpu", torch.float64).numpy()
    if x.size == 0:
        raise ValueError("fit_edges: no valid values to fit edges on")
    if not np.isfinite(x).all():
        raise ValueError("fit_edges: valid values contain non-finite numbers")
    lo, hi = (float(v) for v in np.quantile(x, [q_lo, q_hi]))
    if hi - lo <= 0.0:
        pad = max(1e-3, 1e-3 * abs(lo))
        lo, hi = lo - pad, hi + pad
    return torch.linspace(lo, hi, n_bins + 1, dtype=torch.float64)


@dataclasses.dataclass(frozen=True)
class HistogramEdges:
    """Fixed bin edges per quantity name (e.g. speed [m/s], accel [m/s^2], jerk [m/s^3])."""

    edges: Mapping[str, torch.Tensor]
    """Quantity name -> strictly increasing float64 edges. Shape of each: [n_bins + 1]."""
    fitted_on: str = ""
    """Provenance: which (training) data the edges were fitted on."""
    quantile_range: tuple[float, float] = QUANTILE_RANGE
    """Quantiles the edges span (informational)."""

    def __post_init__(self) -> None:
        for name, e in self.edges.items():
            _check_edges(e, f"edges.{name}", "")

    def __getitem__(self, name: str) -> torch.Tensor:
        if name not in self.edges:
            raise KeyError(f"no histogram edges for {name!r}; have: {', '.join(self.edges)}")
        return self.edges[name]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.edges)

    # ------------------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "fitted_on": self.fitted_on,
            "quantile_range": list(self.quantile_range),
            "edges": {k: [float(v) for v in e.tolist()] for k, e in self.edges.items()},
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json(cls, text: str, source: str | None = None) -> HistogramEdges:
        """Parse :meth:`to_json` output; ``source`` (a file name) prefixes error messages."""
        where = f"{source}: " if source else ""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise HistogramEdgesError(f"{where}not valid JSON ({e})") from e
        check_header(d, FORMAT, VERSION, source or "histogram edges", HistogramEdgesError)
        unknown = set(d) - {"format", "version", "fitted_on", "quantile_range", "edges"}
        if unknown:
            raise HistogramEdgesError(f"{where}unknown field(s) {sorted(unknown)}")
        fitted_on = d.get("fitted_on", "")
        if not isinstance(fitted_on, str):
            raise HistogramEdgesError(f"{where}field 'fitted_on' must be a string")
        qr = d.get("quantile_range", list(QUANTILE_RANGE))
        if (
            not isinstance(qr, list)
            or len(qr) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in qr)
        ):
            raise HistogramEdgesError(
                f"{where}field 'quantile_range' must be two numbers, got {qr!r}"
            )
        raw = d.get("edges")
        if not isinstance(raw, dict) or not raw:
            raise HistogramEdgesError(
                f"{where}field 'edges' must be a non-empty object name -> list of numbers"
            )
        edges = {}
        for name, e in raw.items():
            field = f"edges.{name}"
            if not isinstance(e, list) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in e
            ):
                raise HistogramEdgesError(f"{where}field '{field}' must be a list of numbers")
            t = torch.tensor(e, dtype=torch.float64)
            _check_edges(t, field, where)
            edges[name] = t
        return cls(edges=edges, fitted_on=fitted_on, quantile_range=(float(qr[0]), float(qr[1])))

    def save(self, path: str | Path) -> None:
        atomic_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> HistogramEdges:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise HistogramEdgesError(f"{path}: cannot read histogram edges ({e})") from e
        except UnicodeDecodeError as e:  # a binary file
            raise HistogramEdgesError(f"{path}: not valid JSON ({e})") from None
        return cls.from_json(text, source=str(path))


def _check_edges(e: torch.Tensor, field: str, where: str) -> None:
    if not isinstance(e, torch.Tensor) or e.dim() != 1 or e.numel() < 2:
        raise HistogramEdgesError(f"{where}field '{field}' must be a 1-D tensor/list of >= 2 edges")
    if not torch.isfinite(e).all():
        raise HistogramEdgesError(f"{where}field '{field}' holds a non-finite edge")
    if not (e[1:] > e[:-1]).all():
        raise HistogramEdgesError(f"{where}field '{field}' edges must be strictly increasing")


# ----------------------------------------------------------------------------- histograms
def histogram_counts(
    values: torch.Tensor, valid: torch.Tensor, edges: torch.Tensor
) -> torch.Tensor:
    """Counts of the valid values per bin, pooled over all axes; out-of-range -> end bins.

    Bin i holds edges[i] <= x < edges[i+1] (the last bin also holds x >= edges[-1], bin 0 holds
    x < edges[0]). Returns float64 counts. Shape: [K] with K = len(edges) - 1.
    """
    if values.shape != valid.shape:
        raise ValueError(f"values {tuple(values.shape)} and valid {tuple(valid.shape)} differ")
    e = edges.to(values.device, torch.float64)
    k = e.numel() - 1
    x = values[valid.to(torch.bool)].to(torch.float64)
    # Index of the bin: number of interior edges <= x, which clamps out-of-range to 0 / K-1.
    idx = torch.bucketize(x, e[1:-1], right=True)
    return torch.bincount(idx, minlength=k).to(torch.float64)


def histogram(values: torch.Tensor, valid: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Normalised histogram p_i = count_i / sum(count) of the valid values (see
    :func:`histogram_counts`). Raises ValueError when no value is valid. Shape: [K], float64.
    """
    c = histogram_counts(values, valid, edges)
    total = c.sum()
    if total <= 0:
        raise ValueError("histogram: no valid values")
    return c / total


@register("js_divergence")
def js_divergence(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Jensen-Shannon divergence in bits, batched over leading axes; 0 <= JSD <= 1.

        M = (P + Q) / 2
        JSD(P || Q) = 1/2 KL(P || M) + 1/2 KL(Q || M),   KL(P || M) = sum_i p_i log2(p_i / m_i)

    with 0 log 0 = 0. p and q are non-negative weights over the last axis (normalised here, so
    counts work too); each row must have a positive sum. Shape: [..., K] -> [...], float64.
    """
    if p.shape[-1] != q.shape[-1]:
        raise ValueError(
            f"p and q need the same number of bins, got {p.shape[-1]} and {q.shape[-1]}"
        )
    p = p.to(torch.float64)
    q = q.to(p.device, torch.float64)
    if (p < 0).any() or (q < 0).any():
        raise ValueError("js_divergence: negative probability")
    sp, sq = p.sum(-1, keepdim=True), q.sum(-1, keepdim=True)
    if (sp <= 0).any() or (sq <= 0).any():
        raise ValueError("js_divergence: a distribution sums to 0")
    p, q = p / sp, q / sq
    m = 0.5 * (p + q)

    def kl_to_m(a: torch.Tensor) -> torch.Tensor:
        # a_i > 0 implies m_i > 0, so the ratio is safe where it is used.
        safe_m = torch.where(m > 0, m, torch.ones_like(m))
        ratio = torch.where(a > 0, a / safe_m, torch.ones_like(a))
        return (a * torch.log2(ratio)).sum(-1)

    jsd = 0.5 * kl_to_m(p) + 0.5 * kl_to_m(q)
    return jsd.clamp(0.0, 1.0)


# ----------------------------------------------------------------------------- kinematic realism
def fit_motion_edges(
    xy: torch.Tensor,
    valid: torch.Tensor,
    dt: float,
    *,
    n_bins: int = N_BINS,
    quantile_range: tuple[float, float] = QUANTILE_RANGE,
    fitted_on: str = "",
) -> HistogramEdges:
    """Edges for speed/accel/jerk from (training) tracks xy [..., T, 2], valid [..., T]."""
    return motion_edges_of(
        smoothed_motion(xy, valid, dt),
        n_bins=n_bins,
        quantile_range=quantile_range,
        fitted_on=fitted_on,
    )


def motion_edges_of(
    kin: Motion,
    *,
    n_bins: int = N_BINS,
    quantile_range: tuple[float, float] = QUANTILE_RANGE,
    fitted_on: str = "",
) -> HistogramEdges:
    """:func:`fit_motion_edges` of tracks' smoothed motion ``kin``
    (:func:`~marl_edit.geometry.motion.smoothed_motion`, computed once by a caller that also
    wants their histograms)."""
    edges = {}
    for name in QUANTITIES:
        v, m = kin.get(name)
        if not m.any():
            raise ValueError(
                f"fit_motion_edges: no valid {name} samples (tracks shorter "
                "than the smoothing window?)"
            )
        edges[name] = fit_edges(v, m, n_bins=n_bins, quantile_range=quantile_range)
    return HistogramEdges(edges=edges, fitted_on=fitted_on, quantile_range=tuple(quantile_range))


def motion_histograms(
    xy: torch.Tensor, valid: torch.Tensor, dt: float, edges: HistogramEdges
) -> dict[str, torch.Tensor]:
    """Histograms of smoothed speed/accel/jerk pooled over all tracks and steps.

    xy [..., T, 2], valid [..., T]; select the agents to include (e.g. drop static ones) before the
    call. Returns name -> probs [K_name]. Raises ValueError naming a quantity with no valid sample.
    """
    return motion_histograms_of(smoothed_motion(xy, valid, dt), edges)


def motion_histograms_of(kin: Motion, edges: HistogramEdges) -> dict[str, torch.Tensor]:
    """:func:`motion_histograms` of tracks' smoothed motion ``kin``."""
    out = {}
    for name in QUANTITIES:
        v, m = kin.get(name)
        if not m.any():
            raise ValueError(
                f"motion_histograms: no valid {name} samples (tracks shorter "
                "than the smoothing window?)"
            )
        out[name] = histogram(v, m, edges[name])
    return out


@register("motion_jsd")
def motion_jsd(
    real_xy: torch.Tensor,
    real_valid: torch.Tensor,
    gen_xy: torch.Tensor,
    gen_valid: torch.Tensor,
    dt: float,
    edges: HistogramEdges,
) -> dict[str, float]:
    """JSD (bits) of smoothed speed/accel/jerk histograms, real vs generated, on fixed edges.

    Returns {"speed": ..., "accel": ..., "jerk": ...}, each in [0, 1].
    """
    return motion_jsd_of(
        smoothed_motion(real_xy, real_valid, dt), smoothed_motion(gen_xy, gen_valid, dt), edges
    )


def motion_jsd_of(real: Motion, gen: Motion, edges: HistogramEdges) -> dict[str, float]:
    """:func:`motion_jsd` of the real and generated tracks' smoothed motion."""
    p = motion_histograms_of(real, edges)
    q = motion_histograms_of(gen, edges)
    return {name: float(js_divergence(p[name], q[name])) for name in QUANTITIES}
