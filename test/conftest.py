"""Test isolation: ROS traffic stays on this machine and on a random domain per test session."""
import os
import random

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402


@pytest.fixture()
def graph():
    """A ROS graph of test publishers and subscribers (test/ros_helpers.py), closed after the test."""
    import ros_helpers as rh

    g = rh.Graph("")
    yield g
    g.close()
