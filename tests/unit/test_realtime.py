"""`rtho agent --realtime`: settings, config, the refusal path and the loop thread's scheduling.

The refusal path runs twice: with the permission checks' system calls refusing (monkeypatched,
any machine), and for real in a child process run as `nobody` without capabilities (where this
test process may switch users). The scheduling test applies SCHED_FIFO for real where it is
permitted and checks it stays on the calling thread.
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from click.testing import CliRunner

from rig_agent import realtime as rt
from rig_agent.agent import EXIT_FATAL, Agent
from rig_agent.cli import agent as agent_command
from rig_agent.config import ConfigError, build_config
from rig_agent.realtime import RealtimeRefused, RealtimeSettings, parse_realtime

BASE = {"server": "http://127.0.0.1:8000", "token": "tok", "rig": "numerical"}
REPO = Path(__file__).resolve().parents[2]


def _refuse_fifo(*args: object) -> None:
    raise PermissionError(1, "Operation not permitted")


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        (None, None),
        (False, None),
        ("off", None),
        (True, RealtimeSettings()),
        ("on", RealtimeSettings()),
        ("best-effort", RealtimeSettings(mode="best-effort")),
        ({"priority": 70, "cpu": 0}, RealtimeSettings(priority=70, cpu=0)),
        ({"mode": "off", "priority": 70}, None),
    ],
)
def test_parse_realtime(raw: object, expected: RealtimeSettings | None) -> None:
    assert parse_realtime(raw) == expected


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        ("fast", "realtime must be one of"),
        ({"prio": 80}, r"unknown field\(s\) \['prio'\]"),
        ({"priority": 0}, "realtime.priority must be an integer 1..99"),
        ({"priority": 99.5}, "realtime.priority"),
        ({"cpu": -1}, "realtime.cpu"),
        (3, "realtime must be on, best-effort, off or a mapping"),
    ],
)
def test_parse_realtime_names_the_bad_field(raw: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_realtime(raw, "rig.yaml: ")


def test_config_file_and_flags(tmp_path: Path) -> None:
    f = tmp_path / "rig.yaml"
    f.write_text("realtime: {mode: best-effort, priority: 70}\n")
    cfg = build_config(**BASE, config_file=f)
    assert cfg.realtime == RealtimeSettings(mode="best-effort", priority=70)
    assert cfg.capabilities()["realtime"] == {"mode": "best-effort", "priority": 70, "cpu": None}
    cfg = build_config(**BASE, config_file=f, realtime="on", realtime_cpu=0)
    assert cfg.realtime == RealtimeSettings(mode="on", priority=70, cpu=0)
    assert build_config(**BASE, config_file=f, realtime="off").realtime is None
    assert build_config(**BASE).realtime is None
    with pytest.raises(ConfigError, match="need --realtime"):
        build_config(**BASE, realtime_priority=50)
    with pytest.raises(ConfigError, match=r"realtime\.priority"):
        build_config(**BASE, realtime="on", realtime_priority=500)
    # YAML 1.1 reads on / off as booleans: both forms mean the same
    for text, expected in (
        ("realtime: on\n", RealtimeSettings()),
        ("realtime: {mode: on, cpu: 0}\n", RealtimeSettings(cpu=0)),
        ("realtime: off\n", None),
    ):
        f.write_text(text)
        assert build_config(**BASE, config_file=f).realtime == expected, text
    f.write_text("realtime: sometimes\n")
    with pytest.raises(ConfigError, match=r"rig.yaml: realtime must be one of"):
        build_config(**BASE, config_file=f)


def test_cli_flag_forms() -> None:
    runner = CliRunner()
    bad = runner.invoke(agent_command, ["--server", "http://x:1", "--realtime=sometimes"])
    assert bad.exit_code == 2 and "--realtime" in bad.output
    help_text = runner.invoke(agent_command, ["--help"]).output
    assert "--realtime" in help_text and "best-effort" in help_text


def test_refused_without_cap_sys_nice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "sched_setscheduler", _refuse_fifo)
    with pytest.raises(
        RealtimeRefused, match=r"SCHED_FIFO priority 80 is not permitted.*CAP_SYS_NICE"
    ):
        rt.check(RealtimeSettings())
    found = rt.check(RealtimeSettings(mode="best-effort"))
    assert any("CAP_SYS_NICE" in p for p in found)


def test_refused_with_a_small_memlock_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(resource, "getrlimit", lambda which: (8 << 20, 8 << 20))
    monkeypatch.setattr(rt, "effective_capabilities", lambda status_text=None: 0)
    why = rt.memlock_problem()
    assert why is not None and "RLIMIT_MEMLOCK is 8192 KiB" in why and "CAP_IPC_LOCK" in why
    # CAP_IPC_LOCK lifts the limit
    assert rt.memlock_problem(capabilities=1 << rt.CAP_IPC_LOCK) is None
    monkeypatch.setattr(resource, "getrlimit", lambda which: (resource.RLIM_INFINITY,) * 2)
    assert rt.memlock_problem() is None


def test_capabilities_are_read_from_proc_status() -> None:
    text = "Name:\tpython\nCapInh:\t0000000000000000\nCapEff:\t0000000000804000\n"
    caps = rt.effective_capabilities(text)
    assert caps >> rt.CAP_IPC_LOCK & 1 and caps >> 23 & 1  # CAP_IPC_LOCK, CAP_SYS_NICE
    assert rt.effective_capabilities("Name:\tx\n") == 0


def test_a_cpu_outside_the_affinity_is_refused() -> None:
    missing = max(os.sched_getaffinity(0)) + 1000
    found = rt.problems(RealtimeSettings(mode="best-effort", cpu=missing))
    assert any(f"CPU {missing} is not one this process may run on" in p for p in found)


def test_agent_refuses_to_start_and_says_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(os, "sched_setscheduler", _refuse_fifo)
    cfg = build_config(**BASE, data_dir=tmp_path, realtime="on")
    built: list[object] = []
    runner = Agent(cfg, rig_factory=lambda c: built.append(c))
    with caplog.at_level("ERROR", logger="rig_agent.agent"):
        assert runner.run() == EXIT_FATAL
    assert built == []  # it stopped before touching the rig or the server
    assert "--realtime refused" in caplog.text and "CAP_SYS_NICE" in caplog.text
    assert "--realtime=best-effort" in caplog.text


def _fifo_permitted() -> bool:
    return rt.fifo_problem(rt.DEFAULT_PRIORITY) is None and rt.memlock_problem() is None


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO or mlockall not permitted here")
def test_realtime_thread_applies_to_the_calling_thread_only_and_restores() -> None:
    other_ready, release = threading.Event(), threading.Event()
    other = threading.Thread(target=lambda: (other_ready.set(), release.wait(10.0)))
    other.start()
    other_ready.wait(5.0)
    before = os.sched_getaffinity(0)
    try:
        with rt.realtime_thread(RealtimeSettings(priority=10)) as applied:
            assert applied["sched_fifo"] and applied["mlockall"] and applied["not_applied"] == []
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 10
            assert os.sched_getaffinity(0) == {max(before)} == {applied["cpu"]}
            assert sys.getswitchinterval() == pytest.approx(rt.SWITCH_INTERVAL_S)
            # the heartbeat-like thread started before keeps normal scheduling and every CPU
            assert os.sched_getscheduler(other.native_id) == os.SCHED_OTHER
            assert os.sched_getaffinity(other.native_id) == before
    finally:
        release.set()
        other.join()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getaffinity(0) == before
    assert sys.getswitchinterval() == pytest.approx(0.005)


def test_best_effort_records_what_it_could_not_apply(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "sched_setscheduler", _refuse_fifo)
    with rt.realtime_thread(RealtimeSettings(mode="best-effort", priority=10)) as applied:
        assert not applied["sched_fifo"]
        assert any("SCHED_FIFO priority 10 failed" in w for w in applied["not_applied"])
    with (
        pytest.raises(RealtimeRefused, match="SCHED_FIFO priority 10 failed"),
        rt.realtime_thread(RealtimeSettings(priority=10)),
    ):
        pass


SETPRIV = shutil.which("setpriv")


@pytest.mark.skipif(
    os.geteuid() != 0 or SETPRIV is None, reason="needs root and setpriv to run as nobody"
)
def test_real_refusal_as_an_unprivileged_user() -> None:
    code = (
        "from rig_agent.realtime import RealtimeSettings, check, RealtimeRefused\n"
        "try:\n    check(RealtimeSettings())\nexcept RealtimeRefused as e:\n    print(e)\n"
    )
    cmd = [SETPRIV, "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [*cmd, sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    if done.returncode != 0 and "Permission denied" in done.stderr:
        pytest.skip(f"nobody cannot run this checkout's Python: {done.stderr[-200:]}")
    assert done.returncode == 0, done.stderr
    assert "--realtime refused" in done.stdout and "CAP_SYS_NICE" in done.stdout
    if resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] != resource.RLIM_INFINITY:
        assert "RLIMIT_MEMLOCK" in done.stdout
