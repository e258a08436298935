import os

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two workers on two cores: one thread each (and for the programs the tests start),
    # or OpenMP's spinning threads of one worker take the core the other needs
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


#: the modules that take a minute or more on the two workers, longest first. `make test` schedules whole
#: modules (--dist loadfile) in collection order (--no-loadscope-reorder), so these start first and the
#: many short modules fill in behind them; by default xdist orders modules by their number of tests,
#: which left a 100 s module for the end of one worker while the other idled
SLOW_FIRST = ("test_gui.py", "test_reproduce.py", "test_volume.py", "test_edit_cli.py", "test_cli.py",
              "test_highres.py", "test_propagate.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))     # stable: order within a module kept


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="torch device for the suite (cpu or cuda)")


@pytest.fixture(scope="session")
def device(request):
    dev = request.config.getoption("--device")
    if dev.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip("CUDA not available")
    return torch.device(dev)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module of many small solves: on the shared 2-core machine every small op
    costs milliseconds of thread synchronisation with 2 threads (exp of 2,700 doubles: 8 ms vs 8 µs)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
