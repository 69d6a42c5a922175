"""What the device offers that the compute dtype depends on: matrix units that multiply bf16 fast.

bf16 matmul inputs with float32 accumulation pay off where the hardware multiplies bf16 natively: CPUs with
AMX or AVX512-BF16, NVIDIA GPUs of compute capability 8.0 and later (tensor cores), TPUs. Elsewhere XLA
emulates bf16 and float32 is faster. benchmarks/README.md measures three CPU kinds: OMIGA's bf16 update runs
at 1.5-2.8x float32's on an AMX Xeon, 1.2-2.0x on an AVX512-BF16 EPYC (1 and 5 seeds) and 0.6-0.8x on an
AVX2 EPYC.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
"""/proc/cpuinfo flags of x86 bf16 matrix instructions."""


def _cpuinfo_field(name: str, cpuinfo: Path) -> str | None:
    """The value of the first ``name : value`` line of ``cpuinfo`` (None where absent or unreadable)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(name):
            return line.split(":", 1)[1].strip()
    return None


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU feature flags Linux reports (empty where there is no /proc/cpuinfo)."""
    return frozenset((_cpuinfo_field("flags", cpuinfo) or "").split())


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name as Linux reports it (``platform.processor()`` elsewhere, or ``unknown CPU``)."""
    return _cpuinfo_field("model name", cpuinfo) or platform.processor() or "unknown CPU"


@functools.cache
def has_bf16_matrix_units() -> bool:
    """Whether JAX's default device multiplies bf16 matrices natively."""
    import jax

    device = jax.devices()[0]
    if device.platform in ("gpu", "cuda"):
        capability = getattr(device, "compute_capability", None)
        return capability is not None and float(capability) >= 8.0
    if device.platform == "tpu":
        return True
    return bool(cpu_flags() & BF16_CPU_FLAGS)


def emulated_bf16_note(compute_dtype: str) -> str | None:
    """Why a run whose matmuls are ``compute_dtype`` trains slower than it could, where it is 'bfloat16' on a
    device without bf16 matrix units (XLA emulates bf16 there); None otherwise."""
    if compute_dtype != "bfloat16" or has_bf16_matrix_units():
        return None
    return ("bfloat16 matmuls on a device without bf16 matrix units: XLA emulates them, slower than float32 (a new "
            "or resumed run: --compute-dtype float32, or auto)")
