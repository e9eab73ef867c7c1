"""Stage 1 of device_check.py (the library's CUDA paths), run on the CPU: every check must hold there too."""

import pytest

pytest.importorskip("transformers")

import cuda_paths

ITEMS = dict(cuda_paths.cuda_path_items("cpu"))


@pytest.mark.parametrize("label", list(ITEMS))
def test_check_holds_on_the_cpu(label):
    (row,) = ITEMS[label]()
    assert row["ok"], row


def test_cpu_checks_leave_fp16_to_cuda():
    assert "trainer autocast fp16" not in ITEMS
    assert "trainer autocast fp16" in dict(cuda_paths.cuda_path_items("cuda"))  # only listed, nothing runs
