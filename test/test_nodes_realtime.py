"""Scheduling settings of the controller (``realtime.priority``, ``realtime.gc``):
pbc_formation.nodes.realtime and its use by the controller node."""

import gc
import os
from pathlib import Path

import pytest

from pbc_formation.nodes import realtime as rt

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'


@pytest.fixture
def gc_state():
    """Restore the collector's state whatever a test does to it."""
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    (gc.enable if enabled else gc.disable)()


def test_priority_zero_changes_nothing_and_no_permission_is_a_reason(monkeypatch):
    calls = []
    monkeypatch.setattr(os, 'sched_setscheduler', lambda *a: calls.append(a))
    assert rt.set_fifo_priority(0) is None and calls == []

    def refuse(*_):
        raise PermissionError(1, 'Operation not permitted')
    monkeypatch.setattr(os, 'sched_setscheduler', refuse)
    reason = rt.set_fifo_priority(50)
    assert 'no permission' in reason and 'CAP_SYS_NICE' in reason


def test_priority_applies_to_every_thread_without_inheritance_by_children(monkeypatch):
    calls = []
    monkeypatch.setattr(os, 'sched_setscheduler', lambda tid, pol, prm: calls.append(
        (tid, pol, prm.sched_priority)))
    assert rt.set_fifo_priority(50) is None
    tids = {int(t) for t in os.listdir('/proc/self/task')}
    assert {c[0] for c in calls} == tids
    assert all(c[1] == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK and c[2] == 50 for c in calls)


def test_gc_freeze_and_release(gc_state):
    policy = rt.GcPolicy('freeze')
    policy.apply()
    assert gc.get_freeze_count() > 0 and gc.isenabled()
    policy.release()
    assert gc.get_freeze_count() == 0 and gc.isenabled()


def test_gc_frame_mode_collects_only_when_due_and_release_reenables(gc_state):
    policy = rt.GcPolicy('frame')
    policy.apply()
    assert not gc.isenabled()
    gc.collect()
    policy.after_frame()                       # nothing due: no collection
    assert policy.collections == 0
    junk = [[i] for i in range(3 * policy._threshold)]   # container allocations
    assert gc.get_count()[0] > policy._threshold
    policy.after_frame()
    assert policy.collections == 1 and gc.get_count()[0] < policy._threshold
    del junk
    policy.release()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_gc_auto_leaves_python_alone_and_a_bad_mode_is_an_error(gc_state):
    rt.GcPolicy('auto').apply()
    assert gc.get_freeze_count() == 0 and gc.isenabled()
    with pytest.raises(ValueError):
        rt.GcPolicy('never')


def test_controller_node_applies_and_releases_its_gc_policy(ctx, gc_state):
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.controller import ControllerNode
    node = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('config_file', value=str(SIM)), Parameter('realtime.gc', value='frame')])
    try:
        assert node.gc_policy.mode == 'frame' and not gc.isenabled()
        assert gc.get_freeze_count() > 0 and node.realtime_priority == 0
        # structure: read-only once running
        res = node.set_parameters([Parameter('realtime.gc', value='auto')])[0]
        assert not res.successful
    finally:
        node.destroy_node()
    assert gc.isenabled() and gc.get_freeze_count() == 0
