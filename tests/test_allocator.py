import sys

import pytest

from mamecs.allocator import tune_malloc


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuning_applies_on_linux_and_can_be_turned_off(monkeypatch):
    assert tune_malloc() is True
    monkeypatch.setenv("MAMECS_TUNE_MALLOC", "0")
    assert tune_malloc() is False
