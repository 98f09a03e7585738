"""A servo whose network process dies ends, holding, whatever state it was in."""

from __future__ import annotations

import os
import signal

import pytest
from pairs import wait_for


@pytest.mark.slow
def test_a_slave_servo_whose_network_dies_before_any_master_ends(pair_factory):
    """Measured before: a slave killed before any master paired left its servo running,
    orphaned, at SCHED_FIFO, for over an hour (its watchdog, never having heard a master,
    never tripped, so the servo never counted itself safe to end)."""
    pair = pair_factory(delay_ms=0.0)
    pair.start_slave()
    servo_pid = pair.status("slave")["servo"]["pid"]
    os.kill(pair.slave.pid, signal.SIGKILL)
    pair.slave.wait()

    def servo_gone() -> bool:
        try:
            os.kill(servo_pid, 0)
        except ProcessLookupError:
            return True
        with open(f"/proc/{servo_pid}/stat") as fh:  # a zombie until reaped by init
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"

    wait_for(servo_gone, 30, lambda: f"the slave's servo {servo_pid} still runs")
