"""Shared fixtures. Tests marked `simtime` run on a FastForwardLoop: robot time costs no wall time."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator, Mapping

import pytest

from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.lab.logs import configure_logging
from powderbot.drivers.clock import FastForwardLoop
from tests import lab_processes

# sila2 compiles and registers SiLAFramework.proto when it is first imported. Once onnx has loaded
# protobuf's (upb) descriptor pool first, that registration fails with "duplicate file name
# SiLAFramework.proto", so a test process that loads both (test_sila beside the ONNX tests) imports
# sila2 first. `powderbot sila` itself never imports onnx.
try:
    import sila2.framework  # noqa: F401
except ImportError:  # sila2 is in the `sila` and `test` extras only
    pass


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "simtime: run on simulated time (drivers.clock.FastForwardLoop)")


def pytest_asyncio_loop_factories(
    config: pytest.Config, item: pytest.Item
) -> Mapping[str, Callable[[], asyncio.AbstractEventLoop]]:
    if item.get_closest_marker("simtime"):
        return {"simtime": FastForwardLoop}
    return {"asyncio": asyncio.SelectorEventLoop}


@pytest.fixture(autouse=True)
def no_daemon_left_behind() -> Iterator[None]:
    """Stop the daemon subprocesses a test started itself, even when it failed before stopping them."""
    shared = {id(d) for d in lab_processes.STARTED}  # module-scoped daemons, set up before this fixture
    yield
    for d in [d for d in lab_processes.STARTED if id(d) not in shared]:
        d.stop()


@pytest.fixture
def restore_logging() -> Iterator[None]:
    """Put logging back to the CLI's default after a test that configured it (`powderbot daemon` switches
    to JSON lines); modules ask for it with `pytestmark = pytest.mark.usefixtures("restore_logging")`."""
    yield
    configure_logging(json=False, level="WARNING")


@pytest.fixture(scope="module")
def lab() -> LabConfig:
    """The shipped lab file, loaded once a module; a module whose tests need another lab defines its own."""
    return load_lab(None)
