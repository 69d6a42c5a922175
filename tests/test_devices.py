"""compute_dtype 'auto': bfloat16 exactly where the device has bf16 matrix units, resolved when a config is built."""

from __future__ import annotations

import pytest

from omiga import devices
from omiga.algos import ALGORITHMS, make_config
from omiga.behaviour.matd3 import MATD3Config


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f amx_bf16 amx_tile\nbugs\t\t: spectre_v1\n")
    assert devices.cpu_flags(cpuinfo) == {"fpu", "sse2", "avx512f", "amx_bf16", "amx_tile"}
    assert devices.cpu_flags(cpuinfo) & devices.BF16_CPU_FLAGS == {"amx_bf16"}
    assert devices.cpu_flags(tmp_path / "missing") == frozenset()
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9B14\nflags\t\t: avx2\n")
    assert devices.cpu_model(cpuinfo) == "AMD EPYC 9B14"
    assert devices.cpu_model(tmp_path / "missing")   # platform.processor(), or "unknown CPU"


@pytest.mark.parametrize("units, expected", [(True, "bfloat16"), (False, "float32")])
def test_auto_becomes_the_dtype_it_means_here(monkeypatch, units, expected):
    monkeypatch.setattr(devices, "has_bf16_matrix_units", lambda: units)
    for name in ALGORITHMS:
        assert make_config(name, compute_dtype="auto").compute_dtype == expected, name
        assert make_config(name, compute_dtype="float32").compute_dtype == "float32"
        assert make_config(name, compute_dtype="bfloat16").compute_dtype == "bfloat16"
    assert MATD3Config(compute_dtype="auto").compute_dtype == expected

