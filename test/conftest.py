"""Test isolation: ROS traffic stays on this machine and on a random domain per test session."""
import os
import random

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402

#: test modules that run real DDS (nodes, publishers, subscribers, the lifter as a process)
DDS_MODULES = frozenset({"test_node", "test_node_hostile", "test_node_params", "test_node_startup", "test_node_sync",
                         "test_transport"})
#: test modules that build and install the package (colcon, the ament layout)
BUILD_MODULES = frozenset({"test_colcon"})


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes seconds to a minute (subprocesses, long streams, training)")
    config.addinivalue_line("markers", "dds: real DDS traffic between ROS 2 nodes on this machine")
    config.addinivalue_line("markers", "build: colcon builds and installs the package")


def pytest_collection_modifyitems(config, items):
    """The tiers: `make test-fast` runs what is neither slow, dds nor build; `make test` everything."""
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in DDS_MODULES:
            item.add_marker(pytest.mark.dds)
        if module in BUILD_MODULES:
            item.add_marker(pytest.mark.build)


@pytest.fixture()
def graph():
    """A ROS graph of test publishers and subscribers (test/ros_helpers.py), closed after the test."""
    import ros_helpers as rh

    g = rh.Graph("")
    yield g
    g.close()
