"""The CPU plan: the learner's training thread on a core of its own, checked on real threads."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from services.cpu_plan import ENV_VAR, CpuPlan, claim
from support import thread_cores

CORES = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
needs_two_cores = pytest.mark.skipif(len(CORES) < 2, reason="a plan needs at least 2 cores")


def test_a_plan_reads_back_what_it_writes():
    plan = CpuPlan.parse("3/0,1,2")
    assert plan.training == {3} and plan.others == {0, 1, 2}
    assert str(plan) == "3/0,1,2"
    assert CpuPlan.from_env(plan.to_env({})) == plan
    assert CpuPlan.from_env({}) is None
    assert CpuPlan.from_env({ENV_VAR: "none"}) is None


@pytest.mark.parametrize("text", ["1", "1/", "/0", "1/1", "a/0", "0,1/1,2"])
def test_a_bad_plan_is_refused_with_the_variable_named(text: str):
    with pytest.raises(ValueError, match=ENV_VAR):
        CpuPlan.parse(text)


def test_the_plan_for_a_machine_keeps_the_last_core_for_training():
    assert CpuPlan.for_cores([0, 1], training_threads=1) == CpuPlan.parse("1/0")
    assert CpuPlan.for_cores([4, 2, 3], training_threads=1) == CpuPlan.parse("4/2,3")
    assert CpuPlan.for_cores([0], training_threads=1) is None  # nothing to split
    # torch's OpenMP workers would be moved off the training core with the rest.
    assert CpuPlan.for_cores([0, 1, 2, 3], training_threads=2) is None


@needs_two_cores
def test_the_training_thread_gets_its_core_and_every_other_thread_leaves_it():
    plan = CpuPlan(frozenset(CORES[-1:]), frozenset(CORES[:-1]))
    script = textwrap.dedent(
        f"""
        import os, sys, threading
        from services.cpu_plan import CpuPlan
        stop = threading.Event()
        helpers = [threading.Thread(target=stop.wait) for _ in range(3)]
        for helper in helpers:
            helper.start()
        CpuPlan.parse({str(plan)!r}).pin_training_thread()
        late = threading.Thread(target=stop.wait)  # started by the training thread
        late.start()
        print(threading.get_native_id(), late.native_id, flush=True)
        sys.stdin.readline()
        stop.set()
        """
    )
    child = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        training, late = (int(tid) for tid in child.stdout.readline().split())
        cores = thread_cores(child.pid)
        assert cores.pop(training) == plan.training
        assert cores.pop(late) == plan.training  # a thread inherits its starter's cores
        assert cores and all(c == plan.others for c in cores.values())
    finally:
        child.communicate("\n", timeout=20)
    assert child.returncode == 0


def test_one_run_at_a_time_holds_the_plan(tmp_path: Path):
    lock = tmp_path / "plan.lock"
    # flock locks belong to the open file: ask from a process of its own.
    probe = [
        sys.executable,
        "-c",
        "import pathlib, sys; from services.cpu_plan import claim; "
        "print(claim(pathlib.Path(sys.argv[1])) is None)",
        str(lock),
    ]

    def taken() -> bool:
        result = subprocess.run(probe, capture_output=True, text=True, check=True)
        return result.stdout.strip() == "True"

    first = claim(lock)
    assert first is not None
    assert taken()
    first.close()
    assert not taken()
