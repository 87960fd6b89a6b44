"""The Taichi runtime wrapper: re-initialisation rules and the pinning of CPU worker threads."""
import os
import sys

import pytest

from taichi_bone import runtime
from taichi_bone.errors import BadInput


def test_init_is_idempotent_and_refuses_other_settings():
    info = runtime.current()
    assert runtime.init(arch=info.requested_arch, precision=info.precision, threads=info.threads,
                        debug=info.debug) is info
    with pytest.raises(RuntimeError, match="only once"):
        runtime.init(arch=info.requested_arch, precision="f32" if info.precision == "f64" else "f64")


def test_pin_policy(monkeypatch):
    monkeypatch.delenv("TAICHI_BONE_PIN_THREADS", raising=False)
    n_cpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert runtime._pin_policy(None, None) == n_cpu             # the pool owns the machine: pin
    assert runtime._pin_policy(1, None) == (1 if n_cpu == 1 else 0)   # a limited pool is left to the OS
    assert runtime._pin_policy(None, False) == 0
    assert runtime._pin_policy(n_cpu + 1, True) == 0               # more workers than CPUs: never
    monkeypatch.setenv("TAICHI_BONE_PIN_THREADS", "0")
    assert runtime._pin_policy(None, None) == 0
    assert runtime._pin_policy(None, True) == n_cpu                 # the argument wins over the variable
    monkeypatch.setenv("TAICHI_BONE_PIN_THREADS", "yes")
    with pytest.raises(BadInput, match="TAICHI_BONE_PIN_THREADS"):
        runtime._pin_policy(None, None)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread affinity is read from /proc (Linux)")
def test_pinned_workers_each_own_one_cpu():
    info = runtime.current()
    if not info.pinned_cpus:
        pytest.skip("this session's workers are not pinned (CUDA, one CPU, or a limited pool)")
    assert len(set(info.pinned_cpus)) == len(info.pinned_cpus)
    single = [t for t in os.listdir("/proc/self/task") if len(os.sched_getaffinity(int(t))) == 1]
    assert len(single) >= len(info.pinned_cpus)
    assert {next(iter(os.sched_getaffinity(int(t)))) for t in single} >= set(info.pinned_cpus)
