import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def pytest_addoption(parser):
    """Options of the fuzzer (tests/test_fuzz.py); the defaults are the CI run."""
    g = parser.getgroup("fuzz", "tests/test_fuzz.py")
    g.addoption("--fuzz-cases", type=int, default=None, help="cases to run (default 300)")
    g.addoption("--fuzz-seed", type=int, default=None, help="the fuzzer's seed (default 0)")
    g.addoption("--fuzz-only", default=None, help="comma-separated case indices to run")
    g.addoption("--fuzz-timeout", type=float, default=None, help="scale of the per-case limits")
    g.addoption("--fuzz-report", default=None, help="write every case's outcome to this JSON")
