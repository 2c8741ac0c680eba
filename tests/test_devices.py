"""hfrl.physics.devices: one device normalisation for every layer (``tensor.device == resolve_device(name)``)."""

import pytest
import torch

from hfrl.physics.devices import resolve_device, same_device


@pytest.mark.parametrize("name", ["cpu", "cpu:0", "cpu:3", torch.device("cpu"), torch.device("cpu", 0)])
def test_cpu_spellings_resolve_to_what_a_cpu_tensor_reports(name):
    d = resolve_device(name)
    assert d == torch.device("cpu") and d == torch.zeros(1, device=name).device
    assert same_device(name, "cpu")


def test_auto_without_cuda_is_cpu():
    if torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cuda", torch.cuda.current_device())
    else:
        assert resolve_device("auto") == torch.device("cpu")


@pytest.mark.parametrize("bad", ["gpu", "cuda:x", "", 3.5, None])
def test_bad_names_raise_one_value_error_naming_the_device(bad):
    with pytest.raises(ValueError, match=r"^device=" + repr(bad).replace("(", r"\(").replace(".", r"\.")):
        resolve_device(bad)


def test_same_device():
    assert same_device("cpu:0", torch.device("cpu"))
    assert not same_device("cpu", "meta")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_resolves_to_the_current_index():
    """On CUDA, "cuda" resolves to cuda:<current> — the device a tensor made on "cuda" reports — so an env built
    with device="cuda" accepts actions made on "cuda:0" (the first env step used to refuse them)."""
    i = torch.cuda.current_device()
    assert resolve_device("cuda") == torch.device("cuda", i) == torch.zeros(1, device="cuda").device
    assert same_device("cuda", f"cuda:{i}")
