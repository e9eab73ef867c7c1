"""Fixtures for every test: no test leaks process-wide torch settings into the next."""

import importlib.util
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def load_script():
    """``load_script("name")``: ``scripts/name.py`` imported as a module (scripts are not a package)."""
    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    return load


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """Scripts under test call ``torch.set_num_threads`` (benchmarks and training run on one thread);
    a thread count left changed alters float reduction order, and a later test that compares a
    forward with one computed at import time would then differ in the last bit."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _clear_beit_position_index_cache():
    """transformers caches BEiT's relative-position index in a process-wide ``lru_cache`` keyed on the
    window size alone; built under ``torch.inference_mode`` (the overhead benchmark's tests), it is an
    inference tensor, and any later BEiT training forward at that window size fails ("Inference
    tensors cannot be saved for backward"). Clear it between tests so no test depends on another's mode."""
    yield
    import sys

    for module, cls in (("transformers.models.beit.modeling_beit", "BeitRelativePositionBias"),
                        ("transformers.models.data2vec.modeling_data2vec_vision", "Data2VecVisionRelativePositionBias")):
        if module in sys.modules and hasattr(sys.modules[module], cls):
            fn = getattr(sys.modules[module], cls).generate_relative_position_index
            for cell in fn.__closure__ or ():
                if hasattr(cell.cell_contents, "cache_clear"):
                    cell.cell_contents.cache_clear()
