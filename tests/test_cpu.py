"""``pih.cpu``: the CPU features the arithmetic choices rest on, read from ``/proc/cpuinfo``."""

from __future__ import annotations

from pathlib import Path

from pih.cpu import cpu_flags, cpu_model, describe, exact_int8_dot, native_bf16, vector_class

SAPPHIRE_RAPIDS = ("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz\n"
                   "flags\t\t: fpu sse2 avx2 fma avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8\n\n"
                   "processor\t: 1\n")
EPYC_ROME = ("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
             "flags\t\t: fpu sse2 avx avx2 fma f16c\n")


def _file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    return path


def test_an_amx_cpu_gets_bf16_and_exact_int8(tmp_path: Path) -> None:
    info = _file(tmp_path, SAPPHIRE_RAPIDS)
    flags = cpu_flags(info)
    assert {"avx512_bf16", "amx_tile", "amx_int8"} <= flags and "processor" not in flags
    assert native_bf16(flags) and exact_int8_dot(flags) and vector_class(flags) == "AMX"
    assert describe(info) == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz, AMX"


def test_an_avx2_cpu_gets_fp32_and_the_saturating_int8_range(tmp_path: Path) -> None:
    info = _file(tmp_path, EPYC_ROME)
    flags = cpu_flags(info)
    assert not native_bf16(flags) and not exact_int8_dot(flags) and vector_class(flags) == "AVX2"
    assert describe(info) == "AMD EPYC, AVX2"
    assert vector_class(frozenset({"avx512f", "avx2"})) == "AVX-512"  # AVX-512 without bf16: still fp32
    assert not native_bf16(frozenset({"avx512f", "avx512_vnni"}))


def test_an_unreadable_cpuinfo_takes_the_safe_side(tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    assert cpu_flags(missing) == frozenset() and cpu_model(missing) is None
    assert not native_bf16(frozenset()) and not exact_int8_dot(frozenset())
    assert describe(missing) == "unknown CPU, unknown vector class"


def test_each_flag_alone_gives_its_capability() -> None:
    """Any one of the bf16 flags (a Zen 4 or Cooper Lake has avx512_bf16 without AMX) or of the 32-bit int8 flags
    (an Alder Lake has avx_vnni without AVX-512) is enough. Catches a flag dropped from either set."""
    for flag in ("avx512_bf16", "amx_bf16"):
        assert native_bf16(frozenset({"avx2", flag})) and not exact_int8_dot(frozenset({"avx2", flag})), flag
    for flag in ("avx512_vnni", "avx_vnni", "amx_int8"):
        assert exact_int8_dot(frozenset({"avx2", flag})) and not native_bf16(frozenset({"avx2", flag})), flag
    assert vector_class(frozenset({"sse2", "avx"})) == "other"


def test_the_model_name_is_not_the_model_number_and_fields_come_from_the_first_processor(tmp_path: Path) -> None:
    """Real cpuinfo lists ``model : 143`` before ``model name`` and repeats every field per processor: the model
    name is its own field, and the flags are the first processor's. Catches matching ``model`` or the last block."""
    text = ("processor\t: 0\nvendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel\t\t: 143\n"
            "model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz\nflags\t\t: fpu avx2 avx512f amx_tile\n\n"
            "processor\t: 1\nmodel\t\t: 1\nmodel name\t: Other\nflags\t\t: fpu\n")
    info = _file(tmp_path, text)
    assert cpu_model(info) == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz"
    assert cpu_flags(info) == frozenset({"fpu", "avx2", "avx512f", "amx_tile"})
    assert describe(info) == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz, AMX"
