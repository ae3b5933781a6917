"""Whether this CPU computes in bfloat16 natively, so that ``--bf16`` pays off.

bfloat16 autocast speeds training up only where the CPU has bfloat16 instructions (x86:
AVX512_BF16 or AMX-BF16; Arm: the BF16 extension). Elsewhere PyTorch converts to float32
and back around operations: on a 2-core Cascade Lake virtual machine (AVX-512, no
AVX512_BF16) ``bench/train_step.py --point-head 1`` timed a patch-700 step at 7.56 s under
bf16 autocast and 4.22 s in float32 (1.79x); the bench prints the ratio on any machine.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["cpu_has_native_bf16", "cpu_flags", "slow_bf16_warning"]

#: /proc/cpuinfo flags that mean bfloat16 arithmetic in hardware (x86, then aarch64).
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str] | None:
    """The CPU's feature flags from Linux's cpuinfo (x86 ``flags``, aarch64 ``Features``).

    None where the file is missing or unreadable or lists no flags (macOS, Windows).
    """
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return None


def cpu_has_native_bf16() -> bool | None:
    """True or False when this CPU's bfloat16 support is known, None when it is not.

    True when PyTorch's CPU probe finds AVX512_BF16 or AMX tiles; otherwise the answer comes
    from Linux's cpuinfo flags (which also covers Arm), or is None without them.
    """
    probes = [getattr(torch.cpu, name, None)
              for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if any(callable(probe) and probe() for probe in probes):
        return True
    flags = cpu_flags()
    if flags is None:
        return None
    return bool(flags & NATIVE_BF16_FLAGS)


def slow_bf16_warning(bf16: bool, device: torch.device) -> str | None:
    """A warning for a run that would use bf16 autocast on a CPU without bfloat16 hardware."""
    if not bf16 or device.type != "cpu" or cpu_has_native_bf16() is not False:
        return None
    return ("warning: bf16 autocast is on, but this CPU has no bfloat16 instructions "
            "(no AVX512_BF16, AMX-BF16 or Arm BF16): PyTorch emulates them and training "
            "steps run slower than in float32 (1.8x on an AVX-512 Cascade Lake); "
            "--no-bf16 switches the run to float32")
