"""The paper's piecewise (K-bin) normaliser: plausibility score -> bounded reward in [0, 1].

A raw score (negative ELBO or negative log-likelihood, higher = less plausible) has no fixed scale,
so the editor's intermediate reward maps it through K bins with one linear piece each. The bin
edges e_0 < e_1 < ... < e_K are quantiles of the scores of *training* windows (never held-out
ones), at the equally spaced levels q_k = q_lo + k (q_hi - q_lo) / K, and the reward at edge k is
r_k = 1 - k / K. Inside bin k:

    r(s) = r_k + (r_{k+1} - r_k) (s - e_k) / (e_{k+1} - e_k),     e_k <= s < e_{k+1}
    r(s) = 1 for s < e_0,   r(s) = 0 for s >= e_K                 (clipped outside)

Each bin holds the same share of training scores, so r(s) is a piecewise-linear approximation of
1 - CDF_train(s) (rescaled to the trimmed quantile range): a score typical of real driving gets a
reward near its rank, the worst (1 - q_hi) of real windows and anything less plausible get 0. The
map is continuous (neighbouring pieces share the edge value r_k), monotone decreasing (strictly
inside [e_0, e_K]) and bounded in [0, 1].

Saved as plain JSON (``to_dict``/``from_dict``) or inside a model checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from marl_edit.errors import MarlEditError
from marl_edit.files import atomic_text, check_header

FORMAT = "marl_edit.piecewise_normalizer"
VERSION = 1
N_BINS = 10
"""Default K."""
QUANTILE_RANGE = (0.0, 0.99)
"""Default (q_lo, q_hi): the best training score gets reward 1, the 99th percentile reward 0."""


class NormalizerError(MarlEditError):
    """Malformed normaliser data; the message names the file (if any) and the field."""


@dataclasses.dataclass(frozen=True)
class PiecewiseNormalizer:
    """K linear pieces between strictly increasing score edges; see the module docstring."""

    edges: torch.Tensor
    """Score edges e_0 < ... < e_K. Shape: [K + 1], float64."""
    levels: torch.Tensor
    """Reward at each edge r_k, strictly decreasing from 1 to 0. Shape: [K + 1], float64."""
    fitted_on: str = ""
    """Provenance of the scores the edges were fitted on (training data only)."""

    def __post_init__(self):
        _check(self.edges, self.levels, "")

    @property
    def n_bins(self) -> int:
        return self.edges.numel() - 1

    def __call__(self, score: torch.Tensor) -> torch.Tensor:
        """Reward in [0, 1] of each score (any shape; same shape and dtype out)."""
        return piecewise_linear(score, self.edges, self.levels)

    # ------------------------------------------------------------------------- fitting
    @classmethod
    def fit(
        cls,
        scores: torch.Tensor,
        n_bins: int = N_BINS,
        quantile_range: tuple[float, float] = QUANTILE_RANGE,
        fitted_on: str = "",
    ) -> PiecewiseNormalizer:
        """Edges at quantiles of ``scores`` (finite values only), levels r_k = 1 - k / K.

        Tied quantiles are pulled apart by a tiny step so the edges stay strictly increasing.
        """
        if n_bins < 1:
            raise NormalizerError(f"n_bins must be >= 1, got {n_bins}")
        q_lo, q_hi = quantile_range
        if not 0.0 <= q_lo < q_hi <= 1.0:
            raise NormalizerError(
                f"quantile_range must satisfy 0 <= lo < hi <= 1, got {quantile_range}"
            )
        x = scores.detach().reshape(-1).to("cpu", torch.float64)
        x = x[torch.isfinite(x)]
        if x.numel() < 2:
            raise NormalizerError("fit: need at least two finite scores")
        q = torch.linspace(q_lo, q_hi, n_bins + 1, dtype=torch.float64)
        edges = torch.quantile(x, q)
        for k in range(1, n_bins + 1):  # strictly increasing (K is small)
            step = 1e-6 * (1.0 + abs(float(edges[k - 1])))
            if edges[k] <= edges[k - 1]:
                edges[k] = edges[k - 1] + step
        levels = 1.0 - torch.arange(n_bins + 1, dtype=torch.float64) / n_bins
        return cls(edges=edges, levels=levels, fitted_on=fitted_on)

    # ------------------------------------------------------------------------- I/O
    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "fitted_on": self.fitted_on,
            "edges": [float(v) for v in self.edges.tolist()],
            "levels": [float(v) for v in self.levels.tolist()],
        }

    @classmethod
    def from_dict(cls, d, source: str | None = None) -> PiecewiseNormalizer:
        where = f"{source}: " if source else ""
        check_header(d, FORMAT, VERSION, source or "normaliser", NormalizerError)
        unknown = set(d) - {"format", "version", "fitted_on", "edges", "levels"}
        if unknown:
            raise NormalizerError(f"{where}unknown field(s) {sorted(unknown)}")
        out = {}
        for name in ("edges", "levels"):
            v = d.get(name)
            if not isinstance(v, list) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in v
            ):
                raise NormalizerError(f"{where}field '{name}' must be a list of numbers")
            out[name] = torch.tensor(v, dtype=torch.float64)
        fitted_on = d.get("fitted_on", "")
        if not isinstance(fitted_on, str):
            raise NormalizerError(f"{where}field 'fitted_on' must be a string")
        _check(out["edges"], out["levels"], where)
        return cls(edges=out["edges"], levels=out["levels"], fitted_on=fitted_on)

    def save(self, path: str | Path) -> None:
        """Write the JSON file atomically (:func:`marl_edit.files.atomic_text`)."""
        atomic_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> PiecewiseNormalizer:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except OSError as e:
            raise NormalizerError(f"{path}: cannot read normaliser ({e.strerror})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:  # a binary file is not UTF-8
            raise NormalizerError(f"{path}: not valid JSON ({e})") from None
        return cls.from_dict(d, source=str(path))


def piecewise_linear(s: torch.Tensor, edges: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """r(s) = r_k + (r_{k+1} - r_k) (s - e_k) / (e_{k+1} - e_k) on bin k, clipped to r_0 / r_K.

    s any shape; edges, levels [K + 1]. Computed in float64, returned in s's dtype.
    """
    e = edges.to(s.device, torch.float64)
    r = levels.to(s.device, torch.float64)
    x = s.to(torch.float64)
    k = torch.bucketize(x, e[1:-1], right=True)  # bin index 0..K-1 (out-of-range -> end bins)
    e0, e1, r0, r1 = e[k], e[k + 1], r[k], r[k + 1]
    frac = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0)
    out = r0 + (r1 - r0) * frac
    return out.to(s.dtype if s.is_floating_point() else torch.float64)


def _check(edges, levels, where: str) -> None:
    if not isinstance(edges, torch.Tensor) or edges.dim() != 1 or edges.numel() < 2:
        raise NormalizerError(f"{where}field 'edges' must hold >= 2 numbers")
    if not isinstance(levels, torch.Tensor) or levels.shape != edges.shape:
        raise NormalizerError(
            f"{where}field 'levels' must have as many entries as 'edges' ({edges.numel()})"
        )
    if not (torch.isfinite(edges).all() and torch.isfinite(levels).all()):
        raise NormalizerError(f"{where}fields 'edges'/'levels' must be finite")
    if not (edges[1:] > edges[:-1]).all():
        raise NormalizerError(f"{where}field 'edges' must be strictly increasing")
    if not (levels[1:] < levels[:-1]).all() or levels.min() < 0 or levels.max() > 1:
        raise NormalizerError(f"{where}field 'levels' must decrease strictly within [0, 1]")
