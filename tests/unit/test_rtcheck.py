"""`rtho rt-check`: its parsers fed sample /sys and /proc contents, its verdict, its exit status."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from rig_agent import rtcheck
from rig_agent.rtcheck import (
    Findings,
    dynamic_preempt_mode,
    inspect_system,
    judge_loop,
    parse_cpu_list,
    preemption_model,
    render,
    rt_throttling,
)
from rtho.cli import main

VM_UNAME = "#1 SMP PREEMPT_DYNAMIC @0"
RT_UNAME = "#1 SMP PREEMPT_RT Debian 6.1.90-1 (2024-05-03)"


@pytest.mark.parametrize(
    ("text", "cpus"),
    [("", []), (None, []), ("3", [3]), ("2-3", [2, 3]), ("0,2-4,7\n", [0, 2, 3, 4, 7])],
)
def test_cpu_lists(text: str | None, cpus: list[int]) -> None:
    assert parse_cpu_list(text) == cpus


def test_preemption_model_from_each_source() -> None:
    assert preemption_model("1", VM_UNAME, None, None)["preempt_rt"]
    assert preemption_model(None, RT_UNAME, None, None)["model"] == "PREEMPT_RT"
    assert preemption_model(None, "#1 SMP", None, "CONFIG_PREEMPT_RT=y\n")["preempt_rt"]
    full = preemption_model(None, "#1 SMP PREEMPT Fri", None, None)
    assert not full["preempt_rt"] and full["model"].startswith("PREEMPT (full")
    none = preemption_model(None, "#1 SMP Debian", None, None)
    assert not none["preempt_rt"] and "no forced preemption" in none["model"]
    dyn = preemption_model("0", VM_UNAME, "none voluntary (full) lazy", None)
    assert dyn["model"] == "PREEMPT_DYNAMIC, mode full" and not dyn["preempt_rt"]
    assert "/sys/kernel/debug/sched/preempt" in dyn["source"]


def test_dynamic_mode_falls_back_to_the_command_line_then_the_build() -> None:
    assert dynamic_preempt_mode("(none) voluntary full", None, None)[0] == "none"
    assert dynamic_preempt_mode(None, "quiet preempt=voluntary ro", None)[0] == "voluntary"
    config = "CONFIG_PREEMPT_BUILD=y\nCONFIG_PREEMPT_NONE=y\nCONFIG_PREEMPT_DYNAMIC=y\n"
    mode, source = dynamic_preempt_mode(None, "quiet", config)
    assert mode == "none" and "CONFIG_PREEMPT_NONE" in source
    assert dynamic_preempt_mode(None, None, None)[0] is None


def test_rt_throttling() -> None:
    on = rt_throttling("950000", "1000000")
    assert on["on"] and "950000 of every 1000000" in on["detail"]
    assert rt_throttling("-1", "1000000")["on"] is False
    assert rt_throttling(None, None)["on"] is None


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if rel.endswith(".gz"):
            p.write_bytes(gzip.compress(text.encode()))
        else:
            p.write_text(text + "\n")
    return root


def test_this_kind_of_vm_is_not_ready_and_says_why(tmp_path: Path) -> None:
    """What this development VM shows: PREEMPT_DYNAMIC (none), no isolated CPU, throttling on."""
    root = _tree(
        tmp_path,
        {
            "sys/devices/system/cpu/isolated": "",
            "sys/devices/system/cpu/smt/active": "0",
            "sys/devices/system/cpu/smt/control": "notsupported",
            "proc/sys/kernel/sched_rt_runtime_us": "950000",
            "proc/sys/kernel/sched_rt_period_us": "1000000",
            "proc/cmdline": "console=ttyS0 quiet",
            "proc/config.gz": "CONFIG_PREEMPT_NONE=y\nCONFIG_PREEMPT_DYNAMIC=y\n",
        },
    )
    f = inspect_system(root, VM_UNAME, loop_cpu=1, permission_checks=(lambda: None,))
    assert not f.ready
    text = " | ".join(f.reasons)
    assert "not PREEMPT_RT (PREEMPT_DYNAMIC, mode none)" in text
    assert "no isolated CPU" in text
    assert "RT throttling is on" in text
    assert f.facts["governor"] == "not exposed (no cpufreq)"
    assert f.facts["smt"] == {"active": False, "control": "notsupported"}
    assert f.warnings == []


def test_a_prepared_lab_pc_is_ready(tmp_path: Path) -> None:
    root = _tree(
        tmp_path,
        {
            "sys/kernel/realtime": "1",
            "sys/devices/system/cpu/isolated": "2-3",
            "sys/devices/system/cpu/nohz_full": "2-3",
            "sys/devices/system/cpu/cpu0/cpufreq/scaling_governor": "performance",
            "sys/devices/system/cpu/cpu3/cpufreq/scaling_governor": "powersave",
            "sys/devices/system/cpu/smt/active": "1",
            "proc/sys/kernel/sched_rt_runtime_us": "-1",
        },
    )
    f = inspect_system(root, RT_UNAME, loop_cpu=3, permission_checks=(lambda: None,))
    assert f.ready, f.reasons
    assert f.facts["cpus"] == {"loop_cpu": 3, "isolated": [2, 3], "nohz_full": [2, 3]}
    assert f.facts["governor"] == {0: "performance", 3: "powersave"}
    assert any("powersave" in w for w in f.warnings) and any("SMT" in w for w in f.warnings)
    # the loop pinned outside the isolated set, or a missing permission, is not ready
    f = inspect_system(root, RT_UNAME, loop_cpu=0, permission_checks=(lambda: "no CAP_SYS_NICE",))
    assert "the loop CPU 0 is not isolated" in " ".join(f.reasons)
    assert "no CAP_SYS_NICE" in f.reasons and not f.facts["permissions"]["ok"]


def test_judge_loop_at_half_a_period() -> None:
    loop = {
        "steps": 1024,
        "max_lateness_s": 0.4e-3,
        "late_over_500us": 0,
        "late_over_1ms": 0,
        "p50_lateness_s": 0.0,
        "p99_lateness_s": 5e-6,
        "p999_lateness_s": 2e-5,
        "realtime": {},
    }
    f = Findings()
    judge_loop(f, loop, 1024)  # 400 µs < 488 µs
    assert f.ready
    judge_loop(f, loop, 2048)  # 400 µs > 244 µs
    assert not f.ready and "limit 244 µs" in f.reasons[0]
    f.facts.update(
        kernel={"model": "PREEMPT_RT", "uname_v": RT_UNAME, "source": "x"},
        cpus={"loop_cpu": 1, "isolated": [1], "nohz_full": []},
        rt_throttling={"detail": "off"},
        governor="performance",
        smt={"active": False},
        permissions={"ok": True},
        loop=loop,
    )
    assert "NOT READY for a 2048-Hz paced loop" in render(f, 2048)


def test_cli_bad_input_exits_2() -> None:
    runner = CliRunner()
    for args in (["--rate", "0"], ["--seconds", "0"], ["--seconds", "x"], ["--nope"]):
        result = runner.invoke(main, ["rt-check", *args])
        assert result.exit_code == 2, (args, result.output)


def test_cli_exit_status_follows_the_verdict(monkeypatch: pytest.MonkeyPatch) -> None:
    """A short real loop; the verdict and the exit status agree, whatever this machine is."""
    result = CliRunner().invoke(main, ["rt-check", "--seconds", "0.3", "--json"])
    assert result.exit_code in (0, 1), result.output
    report = json.loads(result.output)
    assert report["ready"] == (result.exit_code == 0) == (report["reasons"] == [])
    assert report["loop"]["steps"] == round(0.3 * 1024)
    assert report["loop"]["max_lateness_s"] >= report["loop"]["p99_lateness_s"] >= 0.0
    # a machine the check finds ready exits 0
    monkeypatch.setattr(rtcheck, "inspect_system", lambda: Findings(facts={}))
    monkeypatch.setattr(
        rtcheck,
        "measure_loop",
        lambda rate, seconds, realtime: {"max_lateness_s": 1e-5, "steps": 10},
    )
    ok = CliRunner().invoke(main, ["rt-check", "--json"])
    assert ok.exit_code == 0 and json.loads(ok.output)["ready"] is True
