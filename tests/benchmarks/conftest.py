import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))  # the benchmark scripts
sys.path.insert(0, str(Path(__file__).parent))  # the test helpers beside this file (bench_helpers)
