"""Test session set-up: Taichi is initialised once per session (CPU, float64)."""
import os
import tempfile
import warnings

import pytest

warnings.filterwarnings("ignore", message=".*getdefaultlocale.*", category=DeprecationWarning)

from taichi_bone import runtime  # noqa: E402

# prepared sections are cached on disk: tests use a fresh folder of their own, never the user's cache
os.environ.setdefault("TAICHI_BONE_CACHE_DIR", tempfile.mkdtemp(prefix="taichi-bone-test-cache-"))


def _cuda_available() -> bool:
    return os.environ.get("TAICHI_BONE_TEST_ARCH", "cpu") == "cuda"


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    arch = os.environ.get("TAICHI_BONE_TEST_ARCH", "cpu")
    debug = os.environ.get("TAICHI_BONE_TEST_DEBUG", "0") == "1"
    return runtime.init(arch=arch, precision="f64", debug=debug)   # threads: TAICHI_BONE_THREADS, else all cores


def pytest_collection_modifyitems(config, items):
    if _cuda_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU (set TAICHI_BONE_TEST_ARCH=cuda on a GPU machine)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
