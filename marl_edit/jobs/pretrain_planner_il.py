"""``marl-edit pretrain planner-il``: behaviour cloning of the AV's future (the ``il`` planner).

Data: the NGSIM train/ window dataset (agent 0 of each window is the AV whose future is cloned),
or highway-env IDM/MOBIL traffic when no NGSIM data exists (or on request); the same loader as
``pretrain forecast`` (:func:`marl_edit.jobs.pretrain_forecast.load_data`). A window is a
sample when its AV is valid now and at least ``min_future`` of the H future steps are valid.

Model: :class:`marl_edit.planners.imitation.ILModel`, its encoder initialised from the
pretrained forecasting encoder (``encoder_path``; default the shipped
``marl_edit/assets/vectornet_forecast.pt``) and fine-tuned at ``lr * encoder_lr_scale``.

Loss: masked Huber of the waypoints, L = sum_h m_h huber(w_h - y_h) / sum_h m_h, averaged over
samples (y: the target waypoints in the AV frame at now).

Augmentation (ChauffeurNet, Bansal et al. 2018), drawn per sample from the job's generator:

- past-motion dropout: with probability ``history_dropout`` the AV's past steps (before now)
  are hidden, so the model cannot just extrapolate its own past;
- perturbation (synthesised recoveries): with probability ``perturb_prob`` the AV's pose now is
  moved by d ~ U(-max_lateral, max_lateral) [m] across its heading and turned by
  dpsi ~ U(-max_yaw, max_yaw) [rad]; its past moves rigidly with it (about the pose now). The
  target is the logged future with the offset fading out,
  y_h = p_h + (1 - s((h + 1) / R)) d n,   s(u) = 3u^2 - 2u^3 (u clipped to [0, 1]),
  R = ``recover_steps``, n the unit normal of the logged heading, expressed in the perturbed
  frame: the model learns to return to the log.

Evaluation (never trained or tuned on): NGSIM heldout/ windows (or highway-env traffic of
another seed). Reported: ADE / FDE of the IL waypoints against the logged AV future and of
constant velocity (``models.forecast.constant_velocity``) on the same targets.

Reproducibility: head initialised under ``torch.manual_seed(seed)`` in a forked RNG; batch order
and augmentation from the job's own generator. After every epoch
``<output>/checkpoint-planner-il.pt`` is written and a re-run with the same output resumes from
it. At the end the weights go to ``<output>/planner_il.pt``; ``install`` copies them over the
shipped ``marl_edit/assets/planner_il.pt``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError
from marl_edit.config.fields import check_device_name, check_in_range, check_int, check_number
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.pretrain_forecast import WindowData, load_data
from marl_edit.planners import imitation as IL
from marl_edit.training import imitation
from marl_edit.training.epochs import EpochRun
from marl_edit.training.imitation import NAME

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "planner_il.yaml"
"""The config file used when none is given (if present: a source checkout)."""
NOT_FINGERPRINTED = (
    "epochs",
    "progress",
    "output",
    "device",
    "threads",
    "eval_batch_size",
    "install",
)
"""Config fields a resumed run may change."""


@dataclasses.dataclass(frozen=True)
class Config(WindowData):
    """Train the imitation (behaviour-cloning) planner on the AV's logged futures."""

    epochs: int = 6
    """Epochs to train (a resumed run continues to this many)."""
    batch_size: int = 64
    """Windows per Adam step."""
    eval_batch_size: int = 128
    """Windows per evaluation forward pass."""
    lr: float = 1e-3
    """Adam learning rate of the head (at epoch 0 of the cosine schedule)."""
    lr_min: float = 1e-4
    """Learning rate at the end of the cosine schedule."""
    lr_schedule_epochs: int = 0
    """Length of the cosine schedule lr -> lr_min in epochs (later epochs stay at lr_min); 0 = a
    constant lr. Separate from ``epochs`` so that a run extended to more epochs stays exact."""
    encoder_lr_scale: float = 0.3
    """The encoder's learning rate relative to the head's (0 = frozen encoder)."""
    grad_clip: float = 5.0
    """Max gradient norm (0 = no clipping)."""
    huber_delta: float = 1.0
    """Huber transition of the waypoint loss [m]."""
    min_future: int = 15
    """A sample needs at least this many valid future steps."""
    history_dropout: float = 0.3
    """Probability of hiding the AV's past motion (past-motion dropout)."""
    perturb_prob: float = 0.5
    """Probability of perturbing the AV's pose now (synthesised recovery)."""
    max_lateral: float = 1.0
    """Largest lateral perturbation [m]."""
    max_yaw: float = 0.1
    """Largest heading perturbation [rad]."""
    recover_steps: int = 15
    """Steps over which the target fades back to the log (R; 15 = 1.5 s)."""
    encoder_path: str | None = None
    """Pretrained encoder (``pretrain forecast``); None = the shipped one; "none" = random."""
    seed: int = 0
    """Seed of the head's weights, the subset, the batch order and the augmentation."""
    output: str | None = None
    """Output folder of the checkpoint and weights; None = $MARL_EDIT_CACHE/planner-il."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:N or mps."""
    threads: int = 1
    """torch intra-op threads (0 = torch's default)."""
    progress: bool = True
    """Print per-epoch lines on stderr."""
    install: bool = False
    """Also copy the weights over the shipped ``marl_edit/assets/planner_il.pt``."""
    planner: IL.ILConfig = IL.ILConfig()
    """The model's horizon / history / head and the closed-loop tracker."""

    def __post_init__(self):
        self.check_window_data()
        for name, low in (
            ("epochs", 0),
            ("lr_schedule_epochs", 0),
            ("batch_size", 1),
            ("eval_batch_size", 1),
            ("min_future", 1),
            ("recover_steps", 1),
            ("seed", 0),
            ("threads", 0),
        ):
            check_int(name, getattr(self, name), low)
        check_number("lr", self.lr, low=0.0)
        check_number("lr_min", self.lr_min, low=0.0, strict=False)
        check_number("encoder_lr_scale", self.encoder_lr_scale, low=0.0, strict=False)
        check_number("grad_clip", self.grad_clip, low=0.0, strict=False)
        check_number("huber_delta", self.huber_delta, low=0.0)
        check_in_range("history_dropout", self.history_dropout, 0.0, 1.0)
        check_in_range("perturb_prob", self.perturb_prob, 0.0, 1.0)
        check_number("max_lateral", self.max_lateral, low=0.0, strict=False)
        check_number("max_yaw", self.max_yaw, low=0.0, strict=False)
        check_device_name("device", self.device)
        if self.min_future > self.planner.horizon:
            raise ConfigError(
                f"min_future ({self.min_future}) must be <= planner.horizon ({self.planner.horizon})"
            )

    def output_dir(self) -> Path:
        from marl_edit.sources.highway import default_cache_dir

        return Path(self.output).expanduser() if self.output else default_cache_dir() / NAME


LEGACY = outputs.legacy_holding(
    f"checkpoint-{NAME}.pt", ("checkpoint-*.pt", "*.pt", "tb", "summary.json")
)
"""An ``output`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def run(cfg: Config) -> dict:
    """Train, evaluate on held-out windows, write the weights; returns the summary."""
    log = (lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None)
    checks.require_device(cfg.device)
    claim = outputs.claim("output", cfg.output_dir(), "pretrain planner-il", legacy=LEGACY)
    out = claim.path
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    try:
        data = load_data(cfg, log)
        log(f"{NAME}: train on {data.description}; evaluate on {data.heldout_description}")
        fp = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
        model, history, train_s = imitation.train(cfg, EpochRun(NAME, data.train, out, fp, log))
        metrics = imitation.evaluate(model, data.heldout, cfg)
        path = IL.save_weights(
            model.cpu(),
            out / "planner_il.pt",
            meta={
                "trained_on": data.description,
                "epochs": cfg.epochs,
                "seed": cfg.seed,
                "heldout": {"data": data.heldout_description, **metrics},
            },
        )
    except BaseException:  # a failed run leaves no half-made folder behind
        outputs.release(claim)
        raise
    finally:
        torch.set_num_threads(threads)
    installed = None
    if cfg.install:
        import shutil

        from marl_edit.files import atomic_with

        installed = str(atomic_with(IL.SHIPPED_WEIGHTS, lambda tmp: shutil.copyfile(path, tmp)))
    return {
        "weights": str(path),
        "installed": installed,
        "checkpoint": str(out / f"checkpoint-{NAME}.pt"),
        "train_data": data.description,
        "heldout_data": data.heldout_description,
        "train_windows": data.train.batch_size,
        "heldout_windows": data.heldout.batch_size,
        "epochs": cfg.epochs,
        "train_loss": history[-1]["loss"] if history else None,
        "history": history,
        "heldout": metrics,
        "beats_constant_velocity": bool(
            metrics["ADE"] < metrics["cv_ADE"] and metrics["FDE"] < metrics["cv_FDE"]
        ),
        "train_seconds": round(train_s, 1),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def report(s: dict) -> str:
    """The summary as the lines ``marl-edit pretrain planner-il`` prints."""
    h = s["heldout"]
    loss = "n/a" if s["train_loss"] is None else f"{s['train_loss']:.4f}"
    return "\n".join(
        [
            f"weights: {s['weights']}"
            + (f" (installed: {s['installed']})" if s["installed"] else ""),
            f"trained on {s['train_data']}: {s['epochs']} epochs, final train loss {loss}",
            f"held-out ({s['heldout_data']}, {h['targets']} AV futures, {h['horizon_s']} s):",
            f"  IL planner       ADE {h['ADE']:.3f} m  FDE {h['FDE']:.3f} m",
            f"  const. velocity  ADE {h['cv_ADE']:.3f} m  FDE {h['cv_FDE']:.3f} m",
            f"trained in {s['train_seconds']} s (total {s['seconds']} s)",
        ]
    )
