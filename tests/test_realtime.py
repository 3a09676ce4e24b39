"""``device.realtime_priority``: the runtime's threads under SCHED_FIFO (``app.affinity.
use_realtime``), the simulators it started before left alone, and a clean error where the
process may not. Which of the two a machine allows is asked of the kernel first, in a throwaway
process, and the runtime must then do exactly that."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_orientation import REPO, needs_release
from test_run_cli import assert_clean_error, dev_profile, run_cli

from app.affinity import scheduling, use_realtime
from app.profile import load_profile
from edge.errors import ConfigError

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"),
                                reason="needs Linux scheduling calls")

PRIORITY = 5


def kernel_allows_fifo(priority: int = PRIORITY) -> bool:
    code = (f"import os\ntry:\n    os.sched_setscheduler(0, os.SCHED_FIFO, "
            f"os.sched_param({priority}))\nexcept PermissionError:\n    raise SystemExit(3)\n")
    return subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_a_priority_outside_the_range_names_the_field(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text('[device]\nrealtime_priority = 120\n[model]\nmanifest = "m.json"\n')
    with pytest.raises(ConfigError, match=r"device.realtime_priority.*120"):
        load_profile(p)
    with pytest.raises(ConfigError, match="not in 1..99"):
        use_realtime(0)


def test_use_realtime_moves_every_thread_and_new_threads_inherit_it() -> None:
    """In a child process, so this test process keeps its scheduling."""
    code = f"""
import os, sys, threading
sys.path.insert(0, {str(REPO)!r})
from app.affinity import use_realtime, scheduling
from edge.errors import ConfigError
idle = threading.Event()
old = threading.Thread(target=idle.wait, daemon=True)
old.start()
try:
    moved = use_realtime({PRIORITY})
except ConfigError as exc:
    print("refused", exc)
    raise SystemExit(0)
seen = []
new = threading.Thread(target=lambda: seen.append(scheduling()))
new.start(); new.join()
print("moved", moved, os.sched_getscheduler(old.native_id) == os.SCHED_FIFO, scheduling(), seen[0])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    if kernel_allows_fifo():
        assert out.startswith("moved ")
        parts = out.split(" ", 3)
        assert int(parts[1]) >= 2 and parts[2] == "True"
        assert parts[3] == f"SCHED_FIFO priority {PRIORITY} SCHED_FIFO priority {PRIORITY}"
    else:
        assert out.startswith("refused device.realtime_priority = 5: this process may not")
        assert "CAP_SYS_NICE" in out and "realtime_priority = 0" in out


def test_this_process_reports_normal_scheduling() -> None:
    if os.sched_getscheduler(0) == os.SCHED_OTHER:
        assert scheduling() == "normal (SCHED_OTHER)"


@needs_release
def test_edge_run_runs_its_threads_realtime_and_leaves_the_simulators_normal(
        tmp_path: Path, shared_data: Path) -> None:
    p = dev_profile(tmp_path, "[device]\n", f"[device]\nrealtime_priority = {PRIORITY}\n")
    if not kernel_allows_fifo():
        proc = run_cli("--profile", str(p), "--data", str(shared_data), "--duration", "2")
        assert proc.returncode == 2
        assert_clean_error(proc, "device.realtime_priority = 5", "CAP_SYS_NICE")
        return
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.run", "--profile", str(p), "--data", str(shared_data),
         "--duration", "60", "--quiet"], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        policies: dict[int, int] = {}
        children: list[int] = []
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
            tasks = Path(f"/proc/{proc.pid}/task")
            policies = {}
            for t in tasks.iterdir():
                try:
                    policies[int(t.name)] = os.sched_getscheduler(int(t.name))
                except OSError:
                    pass
            children = [int(c) for t in tasks.iterdir()
                        for c in (t / "children").read_text().split()]
            if policies and all(v == os.SCHED_FIFO for v in policies.values()) and children:
                break
        assert policies and all(v == os.SCHED_FIFO for v in policies.values()), policies
        assert children, "edge-run started its simulators"
        for child in children:   # the armband and robot simulators
            assert os.sched_getscheduler(child) == os.SCHED_OTHER, child
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=60)
    assert f"scheduling: SCHED_FIFO priority {PRIORITY} for the runtime's" in out, err[-2000:]


@pytest.mark.skipif(os.geteuid() != 0 or not Path("/usr/bin/setpriv").exists(),
                    reason="needs root and setpriv to run a child as an unprivileged user")
def test_an_unprivileged_process_is_refused_and_left_as_it_was(tmp_path: Path) -> None:
    """As ``nobody`` (no CAP_SYS_NICE, RLIMIT_RTPRIO 0 unless raised), with ``-S``: only the
    standard library and the repository are needed."""
    code = f"""
import os, sys
sys.path.insert(0, {str(REPO)!r})
from app.affinity import use_realtime
from edge.errors import ConfigError
try:
    use_realtime({PRIORITY})
except ConfigError as exc:
    print(os.sched_getscheduler(0) == os.SCHED_OTHER, exc)
"""
    out = subprocess.run(["/usr/bin/setpriv", "--reuid=65534", "--regid=65534",
                          "--clear-groups", sys.executable, "-S", "-c", code], cwd=tmp_path,
                         capture_output=True, text=True, check=True).stdout
    assert out.startswith("True device.realtime_priority = 5: this process may not"), out
    assert "setcap cap_sys_nice+ep" in out


def test_edge_run_realtime_flag_is_checked_like_the_profile_field() -> None:
    proc = run_cli("--profile", str(REPO / "profiles" / "dev-2core.toml"), "--realtime", "120")
    assert proc.returncode == 2
    assert_clean_error(proc, "device.realtime_priority", "120")
