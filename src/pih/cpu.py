"""What this machine's CPU can do, for the choices that depend on it (one place).

The arithmetic a path should use differs by CPU: on the Sapphire Rapids development VM (AVX-512,
AMX) bf16 autocast made the ``sim`` pre-training step 1.3x faster than fp32, while on the AVX2-only
AMD EPYC VM (2026-12-17) the same ResNet18 step under bf16 autocast took 66 s against 3.3 s in
fp32 (oneDNN has no bf16 kernels there, 20x slower); int8 dot products accumulate exactly in 32
bits with VNNI or AMX and in saturating 16-bit pair sums without them. Linux reports the features
in ``/proc/cpuinfo``; elsewhere nothing is known and every choice takes its safe side.
"""

from __future__ import annotations

import functools
from pathlib import Path

NATIVE_BF16_FLAGS: frozenset[str] = frozenset({"avx512_bf16", "amx_bf16"})
"""``/proc/cpuinfo`` flags of bf16 arithmetic in hardware (oneDNN's bf16 kernels run on them)."""
EXACT_INT8_FLAGS: frozenset[str] = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
"""``/proc/cpuinfo`` flags of an x86 int8 dot product that accumulates in 32 bits (no saturation)."""


CPUINFO = Path("/proc/cpuinfo")


@functools.lru_cache(maxsize=1)
def _machine_cpuinfo() -> str | None:
    """This machine's ``/proc/cpuinfo``, read once per process (it does not change under it)."""
    return _read(CPUINFO)


def _read(cpuinfo: Path) -> str | None:
    try:
        return cpuinfo.read_text()
    except OSError:
        return None


def _field(text: str | None, name: str) -> str | None:
    """The first processor's ``name`` field of a cpuinfo text, or None."""
    for line in (text or "").splitlines():
        if line.startswith(name):
            return line.split(":", 1)[1].strip()
    return None


def _text(cpuinfo: Path) -> str | None:
    return _machine_cpuinfo() if cpuinfo == CPUINFO else _read(cpuinfo)


def cpu_flags(cpuinfo: Path = CPUINFO) -> frozenset[str]:
    """The CPU's feature flags from ``cpuinfo`` (Linux; the first processor's); empty where it cannot be read."""
    return frozenset((_field(_text(cpuinfo), "flags") or "").split())


def native_bf16(flags: frozenset[str] | None = None) -> bool:
    """True where the CPU computes bf16 in hardware (:data:`NATIVE_BF16_FLAGS`), so bf16 autocast
    pays; ``flags`` default to this machine's (:func:`cpu_flags`)."""
    return bool((cpu_flags() if flags is None else flags) & NATIVE_BF16_FLAGS)


def exact_int8_dot(flags: frozenset[str] | None = None) -> bool:
    """True where int8 dot products accumulate in 32 bits (:data:`EXACT_INT8_FLAGS`); ``flags``
    default to this machine's (:func:`cpu_flags`)."""
    return bool((cpu_flags() if flags is None else flags) & EXACT_INT8_FLAGS)


def cpu_model(cpuinfo: Path = CPUINFO) -> str | None:
    """The CPU's model name from ``cpuinfo`` (Linux), or None."""
    return _field(_text(cpuinfo), "model name")


def vector_class(flags: frozenset[str] | None = None) -> str:
    """The widest x86 vector extension the CPU has: ``AMX``, ``AVX-512``, ``AVX2`` or ``other``
    (what the BLAS and oneDNN kernels, and so the last bits of every float result, depend on)."""
    flags = cpu_flags() if flags is None else flags
    for name, flag in (("AMX", "amx_tile"), ("AVX-512", "avx512f"), ("AVX2", "avx2")):
        if flag in flags:
            return name
    return "other"


def describe(cpuinfo: Path = CPUINFO) -> str:
    """``"<model name>, <vector class>"`` of this machine's CPU, for provenance records."""
    flags = cpu_flags(cpuinfo)
    return f"{cpu_model(cpuinfo) or 'unknown CPU'}, {vector_class(flags) if flags else 'unknown vector class'}"
