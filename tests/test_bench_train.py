"""experiments/bench_train.py: both critics timed at the same precision, their losses agreeing."""

import math

import pytest
import torch

pytestmark = pytest.mark.usefixtures("one_thread")


def test_each_precision_times_the_batched_critic_against_the_looped_one(train_bench, capsys):
    for precision in ("float32", "bfloat16"):
        train_bench.bench(4, 32, 1, 1, precision, torch.device("cpu"))
    rows = [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("| 4 |")
    ]
    expected = [(p, c) for p in ("float32", "bfloat16") for c in ("batched", "looped")]
    assert [(row[2], row[3]) for row in rows] == expected
    for row in rows:
        ms_update, speed_up, ms_critic, critic_speed_up, gap = map(float, row[5:])
        assert all(math.isfinite(x) and x > 0 for x in (ms_update, speed_up, ms_critic))
        if row[3] == "looped":
            assert speed_up == critic_speed_up == 1.0
        # The first update's losses agree: the same weights computing the same thing.
        assert gap < (1e-5 if row[2] == "float32" else 1e-2)
