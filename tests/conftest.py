import importlib.util
import os
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings

from mamecs.allocator import tune_malloc

# CI runs on 2 cores: keep property tests bounded, free of wall-clock deadlines and
# derandomized (the same examples every run); HYPOTHESIS_PROFILE=dev searches wider.
settings.register_profile(
    "ci",
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
tune_malloc()


@pytest.fixture
def one_thread():
    """Small networks and policies: one thread avoids OpenMP stalls on a busy 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def load_experiment(name: str):
    """``experiments/<name>.py`` as a module (experiments/ is not a package)."""
    path = Path(__file__).resolve().parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def recorder():
    return load_experiment("record_episode")


@pytest.fixture
def sweep():
    return load_experiment("sweep_ceiling")


@pytest.fixture
def train_bench(monkeypatch):
    # bench_train imports its sibling experiments/machine.py
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    return load_experiment("bench_train")
