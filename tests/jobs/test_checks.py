"""The checks every job config runs: ranges, device names, device availability, output paths."""

import math

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_device_name
from marl_edit.errors import MarlEditError
from marl_edit.jobs import checks, data_build, pretrain_anchors, pretrain_plausibility, simulate


@pytest.mark.parametrize("name", ["cpu", "cuda", "cuda:0", "cuda:12", "mps"])
def test_device_names_accepted(name):
    check_device_name("device", name)
    assert simulate.Config(device=name).device == name


@pytest.mark.parametrize("name", ["gpu", "CUDA", "cuda:", "cuda:x", "cpu ", "", "cuda:0:1"])
def test_device_names_refused_naming_field_and_value(name):
    with pytest.raises(ConfigError, match=rf"device must be .*got {name!r}"):
        simulate.Config(device=name)


def test_cuda_refused_when_not_available(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(checks.DeviceError, match=r"device: 'cuda:1' requested but CUDA is not"):
        checks.require_device("cuda:1")
    checks.require_device("cpu")
    assert issubclass(checks.DeviceError, MarlEditError)


@pytest.mark.parametrize(
    "make, needle",
    [
        (lambda: simulate.Config(n=0), "n must be >= 1, got 0"),
        (lambda: simulate.Config(seed=-1), "seed must be >= 0, got -1"),
        (lambda: simulate.Config(workers=0), "workers must be >= 1, got 0"),
        (lambda: data_build.Config(n=0), "n must be >= 1, got 0"),
        (lambda: data_build.Config(seed=-2), "seed must be >= 0, got -2"),
        (lambda: pretrain_anchors.Config(k=0), "k must be >= 1, got 0"),
        (lambda: pretrain_anchors.Config(min_speed=math.nan), "min_speed must be a finite number"),
        (lambda: pretrain_plausibility.Config(lr=math.inf), "lr must be a finite number > 0"),
        (lambda: pretrain_plausibility.Config(grad_clip=-1.0), "grad_clip must be a finite"),
        (lambda: pretrain_plausibility.Config(val_fraction=math.nan), "val_fraction must be in"),
        (lambda: pretrain_plausibility.Config(device="gpu"), "device must be"),
        (lambda: pretrain_plausibility.Config(threads=-1), "threads must be >= 0, got -1"),
    ],
)
def test_out_of_range_values_name_the_field(make, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        make()


def test_one_data_source_enum_serves_both_jobs():
    assert data_build.DataSource is pretrain_plausibility.DataSource
    assert pretrain_plausibility.DataSource("ngsim") is pretrain_plausibility.DataSource.COMMONROAD
    with pytest.raises(ConfigError, match="source: 'file' is for pretraining"):
        data_build.Config(source=data_build.DataSource.FILE)
    with pytest.raises(ConfigError, match="data: 'argoverse2' is not a pretraining source"):
        pretrain_plausibility.Config(data=pretrain_plausibility.DataSource.ARGOVERSE2)


def test_writable_refuses_a_path_under_a_file_and_an_existing_entry_of_the_wrong_kind(tmp_path):
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(checks.OutputPathError, match=r"out: cannot create .*f/x.pt: .*is not a"):
        checks.writable("out", f / "x.pt")
    with pytest.raises(checks.OutputPathError, match=r"out: .*exists and is not a folder"):
        checks.writable("out", f, folder=True)
    with pytest.raises(checks.OutputPathError, match=r"out: .*exists and is not a file"):
        checks.writable("out", tmp_path)
    assert (
        checks.writable("out", tmp_path / "new" / "deeper" / "x.pt") == tmp_path / "new/deeper/x.pt"
    )
    assert not (tmp_path / "new").exists()
