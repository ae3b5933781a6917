"""Detection of bfloat16 hardware, behind ``hsurf train``'s warning about emulated bf16."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from hsurf.training import precision  # noqa: E402

X86_CASCADE_LAKE = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx2 fma avx512f avx512bw avx512_vnni
bugs\t\t: spectre_v1
"""
X86_SAPPHIRE_RAPIDS = X86_CASCADE_LAKE.replace("avx512_vnni", "avx512_vnni avx512_bf16 amx_bf16")
ARM_NEOVERSE_V1 = """processor\t: 0
BogoMIPS\t: 2100.00
Features\t: fp asimd evtstrm aes sha2 crc32 atomics sve bf16 i8mm
CPU implementer\t: 0x41
"""


@pytest.mark.parametrize(("text", "native"), [
    (X86_CASCADE_LAKE, False),
    (X86_SAPPHIRE_RAPIDS, True),
    (ARM_NEOVERSE_V1, True),
    (ARM_NEOVERSE_V1.replace(" bf16", ""), False),
], ids=["x86-avx512", "x86-amx", "arm-bf16", "arm-plain"])
def test_cpuinfo_flags_decide_when_torch_finds_nothing(tmp_path, monkeypatch, text, native):
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    flags = precision.cpu_flags(path)
    assert flags is not None and ("avx512f" in flags or "asimd" in flags)
    assert "GenuineIntel" not in flags and "0x41" not in flags  # only the flags line is read
    monkeypatch.setattr(precision, "cpu_flags", lambda: flags)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert precision.cpu_has_native_bf16() is native


def test_unknown_cpu_gives_none_and_torch_probe_wins(tmp_path, monkeypatch):
    assert precision.cpu_flags(tmp_path / "missing") is None
    (tmp_path / "empty").write_text("processor\t: 0\n")
    assert precision.cpu_flags(tmp_path / "empty") is None
    monkeypatch.setattr(precision, "cpu_flags", lambda: None)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert precision.cpu_has_native_bf16() is None
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert precision.cpu_has_native_bf16() is True
    # A PyTorch without the probes falls back to the flags.
    monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported")
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported")
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx512_bf16"}))
    assert precision.cpu_has_native_bf16() is True


@pytest.mark.parametrize(("bf16", "device", "native", "warns"), [
    (True, "cpu", False, True),
    (True, "cpu", True, False),
    (True, "cpu", None, False),  # unknown: no claim either way
    (False, "cpu", False, False),
    (True, "cuda", False, False),  # a GPU's bf16 is not the CPU's
])
def test_warning_only_for_bf16_on_a_cpu_without_it(monkeypatch, bf16, device, native, warns):
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: native)
    message = precision.slow_bf16_warning(bf16, torch.device(device))
    assert (message is not None) is warns
    if warns:
        assert "no bfloat16 instructions" in message and "--no-bf16" in message
