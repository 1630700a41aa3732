"""benchmarks/speed.py judges its own conditions, and benchmarks/gpu_check.sh refuses a machine without a GPU.

The judging is tested as pure functions on made-up peaks, loads and rows, and main() with its workers
replaced by fakes: nothing here times anything real.
"""

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import ROOT

spec = importlib.util.spec_from_file_location("speed", ROOT / "benchmarks" / "speed.py")
speed = importlib.util.module_from_spec(spec)
spec.loader.exec_module(speed)

PEAK = {"fp32": 100.0, "bf16": 400.0}
IDLE = [0.1, 0.2, 0.2]


def test_the_machine_line_names_the_instruction_sets_sweep_py_records(monkeypatch):
    """Every benchmark's first line names the CPU as sweep.py's done.json does: two CPUs that both say
    "AMD EPYC" (one with AVX-512 and native bf16, one with AVX2 only) are told apart by their flags."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sweep

    monkeypatch.setattr(sweep, "machine", lambda: {"cpu": "AMD EPYC", "cores": 2, "flags": ["avx2", "avx512_bf16"]})
    assert speed.cpu() == "AMD EPYC (avx2, avx512_bf16), 2 cores"
    assert speed.machine().startswith("AMD EPYC (avx2, avx512_bf16), 2 cores, torch " + torch.__version__)
    monkeypatch.setattr(sweep, "machine", lambda: {"cpu": "Xeon", "cores": 4, "flags": []})
    assert speed.cpu() == "Xeon (none of avx2, avx512f, avx512_bf16, amx_bf16), 4 cores"


# --------------------------------------------------------------------------------------------------
# The pure judges.
# --------------------------------------------------------------------------------------------------
def test_steady_conditions_pass():
    assert speed.judge_conditions(PEAK, {"fp32": 90.0, "bf16": 420.0}, IDLE, [1.9, 1.0, 0.5], 2, 0.02) == []


def test_the_peak_matmul_shrinks_where_a_precision_is_emulated():
    # fp32 on a 2-core CPU (a 256 product in 0.3 ms, ~110 GFLOP/s), bf16 emulated there (26 ms), a GPU's
    # probe that is all launch latency, and a probe slower than the limit
    assert speed.peak_matmul_size(0.3e-3, 2048) == 2048
    assert speed.peak_matmul_size(26e-3, 2048) == 512
    assert speed.peak_matmul_size(20e-6, 8192) == 8192
    assert speed.peak_matmul_size(2.0, 2048) == 256


def test_the_peak_worker_times_each_precision_for_at_most_peak_timed_s(monkeypatch):
    """On a fake clock where every timed stretch lasts one second (the 256 x 256 probe too, so the
    products stay 256 x 256 and cheap), each precision's best-of stops at the first stretch past
    PEAK_TIMED_S: the worker then ends within --budget's PEAK_S on a CPU whose real products are slow
    (it took 26 s on a Zen 1 at 10 s a precision)."""
    clock = iter(range(10_000))
    monkeypatch.setattr(speed.time, "perf_counter", lambda: float(next(clock)))
    peaks = speed.worker_peak({"device": "cpu"}, None, None)
    assert set(peaks) == {"fp32", "bf16"}
    stretches = next(clock) // 2 - 2  # two clock reads a stretch, less the two probes
    assert stretches == 2 * (int(speed.PEAK_TIMED_S) + 1)
    assert all(v == pytest.approx(2 * 256**3 / 0.25 / 1e9) for v in peaks.values())  # 4 products a second


def test_peaks_that_disagree_are_named():
    (warning,) = speed.judge_conditions(PEAK, {"fp32": 40.0, "bf16": 390.0}, IDLE, IDLE, 2, 0.0)
    assert "fp32" in warning and "100 GFLOP/s before" in warning and "40 after" in warning and "60.0%" in warning
    assert "bf16" not in warning  # 2.5% apart: within the tolerance
    # Just inside and just outside 15% of the larger, either way round.
    assert speed.judge_conditions({"fp32": 100.0}, {"fp32": 85.5}, IDLE, IDLE, 2, 0.0) == []
    assert len(speed.judge_conditions({"fp32": 84.0}, {"fp32": 100.0}, IDLE, IDLE, 2, 0.0)) == 1
    # No peak after the rows (a stopped run): nothing to compare.
    assert speed.judge_conditions(PEAK, None, IDLE, IDLE, 2, 0.0) == []


def test_a_busy_start_is_named():
    (warning,) = speed.judge_conditions(PEAK, PEAK, [1.95, 1.2, 0.6], IDLE, 2, 0.0)
    assert "busy machine" in warning and "1.95 at the start on 2 cores" in warning and "limit 1.00" in warning
    assert speed.judge_conditions(PEAK, PEAK, [1.0, 1.0, 1.0], IDLE, 2, 0.0) == []  # at the limit: not above it
    assert speed.judge_conditions(PEAK, PEAK, [7.0, 7.0, 7.0], IDLE, 16, 0.0) == []  # 16 cores allow 8


def test_other_processes_during_the_rows_are_named():
    (warning,) = speed.judge_conditions(PEAK, PEAK, IDLE, [3.9, 2.0, 1.0], 2, 0.48)
    assert "other processes took 48% of the CPU time" in warning and "load at the end 3.90" in warning
    # The end load alone is not judged where the CPU share is known: it holds this run's own workers.
    assert speed.judge_conditions(PEAK, PEAK, IDLE, [2.0, 1.5, 1.0], 2, 0.03) == []
    # Without /proc/stat (share None) the end load is judged, allowing `cores` of this run's own threads.
    assert speed.judge_conditions(PEAK, PEAK, IDLE, [2.9, 2.0, 1.0], 2, None) == []
    assert "3.10 at the end" in speed.judge_conditions(PEAK, PEAK, IDLE, [3.1, 2.0, 1.0], 2, None)[0]


def test_others_cpu_share_from_samples():
    start = dict(wall=100.0, machine=1000.0, cpus=2, own=50.0)
    # 10 s on 2 CPUs = 20 CPU s; the machine was busy 16 s of which 6 were this run's: others took 10 of 20.
    assert speed.others_cpu_share(start, dict(wall=110.0, machine=1016.0, cpus=2, own=56.0)) == pytest.approx(0.5)
    assert speed.others_cpu_share(start, dict(wall=110.0, machine=1006.0, cpus=2, own=56.5)) == 0.0  # tick rounding
    assert (
        speed.others_cpu_share(dict(start, machine=None), dict(wall=110.0, machine=None, cpus=None, own=56.0)) is None
    )
    sample = speed.cpu_sample()  # the real reading has the fields the judge needs
    assert set(sample) == {"wall", "machine", "cpus", "own"} and sample["own"] > 0


def test_efficiency_above_110_percent_is_an_artefact():
    assert speed.efficiency_text(0.93) == "93%"
    assert speed.efficiency_text(1.10) == "110%"  # the limit itself is a result
    assert speed.efficiency_text(1.18) == "118%*"
    assert speed.efficiency_text(None) == "–"
    rows = [
        dict(row="pqn:hadamax:fp32", efficiency=10.76),
        dict(row="pqn:nature:fp32", efficiency=0.9),
        dict(row="dqn:nature:fp32", efficiency=20.69),
        dict(row="c51:nature:fp32", status="not present"),
    ]
    (warning,) = speed.judge_rows(rows)
    assert (
        "measurement artefact" in warning
        and "pqn:hadamax:fp32 (1076%)" in warning
        and "dqn:nature:fp32 (2069%)" in warning
    )
    assert "pqn:nature:fp32" not in warning
    assert speed.judge_rows(rows[1:2]) == []


def test_strict_exit_code():
    assert speed.exit_code(["busy machine: ..."], strict=True) == speed.STRICT_EXIT != 0
    assert speed.exit_code(["busy machine: ..."], strict=False) == 0
    assert speed.exit_code([], strict=True) == 0


def table_row(**extra):
    row = dict(
        speed.parse_row("pqn:hadamax:fp32"),
        switches="fp32",
        env_sps=3000.0,
        learner_sps=1000.0,
        bound_sps=750.0,
        e2e_sps=700.0,
        e2e_steady_sps=720.0,
        efficiency=0.93,
        flops_per_step=2.2e9,
        gflops=198.0,
        peak_share=0.4,
        peak_rss_mb=1500.0,
    )
    return row | extra


def test_the_table_says_so_in_its_first_line():
    meta = dict(
        machine="test machine",
        peak_start=PEAK,
        peak_end={"fp32": 40.0, "bf16": 390.0},
        peak=PEAK,
        load_start="1.95 1.20 0.60",
        load_end="2.00 1.50 1.00",
        others_cpu_share=0.3,
        mode="quick",
        env_id="Breakout-v5",
        date="today",
    )
    rows = [table_row(efficiency=1.18), table_row(row="pqn:nature:fp32", module="pqn_hadamax", encoder="nature")]
    meta["warnings"] = speed.judge_conditions(
        PEAK, meta["peak_end"], [1.95, 1.2, 0.6], [2.0, 1.5, 1.0], 2, 0.3
    ) + speed.judge_rows(rows)
    lines = speed.markdown(meta, rows).splitlines()
    assert lines[0].startswith("WARNING: this run cannot be trusted: the fp32 matmul peak was 100 GFLOP/s before")
    assert "1.95 at the start" in lines[0] and "30% of the CPU time" in lines[0] and "(118%)" in lines[0]
    assert "before the rows: fp32 100, bf16 400; after: fp32 40, bf16 390" in lines[2]
    assert "| 750 | 700 | 720 | 118%* | 2.200 |" in "\n".join(lines)  # flagged in the cell, not a plain result
    assert "| 750 | 700 | 720 | 93% | 2.200 |" in "\n".join(lines)
    assert any(line.startswith("\\* Above 110%") and "artefact" in line for line in lines)


def test_a_trusted_table_keeps_its_format():
    meta = dict(
        machine="test machine",
        peak_start=PEAK,
        peak_end=PEAK,
        peak=PEAK,
        load_start="0.10 0.20 0.20",
        load_end="1.90 1.00 0.50",
        others_cpu_share=0.01,
        mode="quick",
        env_id="Breakout-v5",
        date="today",
        warnings=[],
    )
    table = speed.markdown(
        meta,
        [
            table_row(),
            table_row(row="dqn:nature:fp32", module="dqn_hadamax", encoder="nature", e2e_steady_sps=None),
            table_row(status="not run (time)"),
        ],
    )
    assert table.startswith("Machine: test machine.") and "WARNING" not in table and "Above 110%" not in table
    assert (
        "| pqn_hadamax.py | hadamax | fp32 | 3,000 | 1,000 | 750 | 700 | 720 | 93% | 2.200 | 198.0 | 40% | 1,500 |"
        in table
    )
    assert "| dqn_hadamax.py | nature | fp32 | 3,000 | 1,000 | 750 | 700 | – | 93% |" in table  # already steady
    header, rule, *_ = [line for line in table.splitlines() if line.startswith("|")]
    assert "| end-to-end | steady | efficiency |" in header
    not_run = next(line for line in table.splitlines() if "not run (time)" in line)
    assert header.count("|") == rule.count("|") == not_run.count("|") == 14  # 13 columns


# --------------------------------------------------------------------------------------------------
# main() with fake workers: the warnings reach the JSON and --strict's exit status.
# --------------------------------------------------------------------------------------------------
def fake_run(
    monkeypatch,
    tmp_path,
    peaks,
    loads,
    busy_cpu_s,
    e2e_sps,
    strict,
    rows=("pqn:hadamax:fp32",),
    stop_at=None,
    more_argv=(),
    timeouts=None,
):
    """speed.main() over fake measurements. peaks/loads: before and after; busy_cpu_s: CPU seconds the
    machine spent beyond this run's own over the 10 fake seconds of the run (2 CPUs); stop_at: the kind of
    worker call that gets SIGTERM; timeouts: a list that gets (kind, timeout) of every measurement.
    Returns (exit status, the JSON, the table)."""
    peaks, loads = iter(peaks), iter(loads)
    samples = iter([dict(wall=0.0, machine=0.0, cpus=2, own=0.0), dict(wall=10.0, machine=busy_cpu_s, cpus=2, own=0.0)])
    calls, timeouts = [], [] if timeouts is None else timeouts

    def worker(kind, spec, env_id, quick, timeout, device="cpu"):
        calls.append(kind)
        timeouts.append((kind, timeout))
        if kind == stop_at and calls.count(kind) == 2:
            raise speed.Stopped()
        if kind == "peak":
            peak = next(peaks)
            if isinstance(peak, Exception):
                raise peak
            return peak
        if kind == "env":
            return dict(env_sps=1000.0, num_envs=128, num_eval_envs=8)
        return dict(learner_sps=1000.0, flops_per_step=1e9, act_share=0.5)

    monkeypatch.setattr(speed, "run_worker", worker)

    def e2e(spec, env_id, sizes, timeout, device="cpu"):
        timeouts.append(("e2e", timeout))
        return dict(e2e_sps=e2e_sps, e2e_steps=512, e2e_wall_s=1.0)

    monkeypatch.setattr(speed, "run_e2e", e2e)
    monkeypatch.setattr(speed, "load_average", lambda: next(loads))
    monkeypatch.setattr(speed, "cpu_sample", lambda: next(samples))
    monkeypatch.setattr(speed, "machine", lambda device="cpu": "fake machine")
    monkeypatch.setattr(speed.os, "cpu_count", lambda: 2)
    argv = (
        [
            "speed.py",
            "--quick",
            "--device",
            "cpu",
            "--rows",
            *rows,
            "--json",
            str(tmp_path / "s.json"),
            "--markdown",
            str(tmp_path / "s.md"),
        ]
        + (["--strict"] if strict else [])
        + list(more_argv)
    )
    monkeypatch.setattr(sys, "argv", argv)
    handler = signal.getsignal(signal.SIGTERM)  # main() installs its own (and ignores SIGTERM once stopped)
    try:
        with pytest.raises(SystemExit) as exit_info:
            speed.main()
    finally:
        signal.signal(signal.SIGTERM, handler)
    return exit_info.value.code, json.loads((tmp_path / "s.json").read_text()), (tmp_path / "s.md").read_text()


def test_main_untrusted_strict_exits_non_zero(monkeypatch, tmp_path, capsys):
    code, result, table = fake_run(
        monkeypatch,
        tmp_path,
        [PEAK, {"fp32": 40.0, "bf16": 400.0}],
        [[1.9, 1.0, 0.5], [3.5, 2.0, 1.0]],
        busy_cpu_s=8.0,
        e2e_sps=590.0,
        strict=True,
    )
    assert code == speed.STRICT_EXIT
    meta, (row,) = result["meta"], result["rows"]
    assert meta["trusted"] is False and len(meta["warnings"]) == 4, meta["warnings"]
    assert meta["peak_start"] == PEAK and meta["peak_end"]["fp32"] == 40.0 and meta["peak"] == PEAK
    assert meta["load_avg_start"] == [1.9, 1.0, 0.5] and meta["others_cpu_share"] == pytest.approx(0.4)
    assert row["efficiency"] == pytest.approx(590 / 500) and row["efficiency_artefact"] is True
    assert table.splitlines()[0].startswith("WARNING: this run cannot be trusted:")
    assert "118%*" in table
    assert "error: --strict" in capsys.readouterr().err


def test_main_untrusted_without_strict_still_records(monkeypatch, tmp_path):
    code, result, table = fake_run(
        monkeypatch, tmp_path, [PEAK, PEAK], [[1.9, 1.0, 0.5], IDLE], busy_cpu_s=0.0, e2e_sps=450.0, strict=False
    )
    assert code == 0 and result["meta"]["trusted"] is False
    (warning,) = result["meta"]["warnings"]
    assert "1.90 at the start" in warning and table.startswith("WARNING:")


def test_main_trusted_strict_exits_zero(monkeypatch, tmp_path):
    code, result, table = fake_run(
        monkeypatch,
        tmp_path,
        [PEAK, {"fp32": 95.0, "bf16": 410.0}],
        [IDLE, [1.9, 1.0, 0.5]],
        busy_cpu_s=0.5,
        e2e_sps=450.0,
        strict=True,
    )
    assert code == 0 and result["meta"]["trusted"] is True and result["meta"]["warnings"] == []
    assert result["meta"]["peak"] == {"fp32": 100.0, "bf16": 410.0}  # % peak against the better of the two
    assert result["rows"][0]["peak_share"] == pytest.approx(1e9 * 450 / 1e9 / 100.0)
    assert table.startswith("Machine: fake machine.") and "| 90% |" in table


def test_main_stopped_writes_what_it_measured(monkeypatch, tmp_path):
    rows = ("pqn:hadamax:fp32", "pqn:nature:fp32", "pqn:hadamax:bf16")
    code, result, table = fake_run(
        monkeypatch,
        tmp_path,
        [PEAK],
        [IDLE, IDLE],
        busy_cpu_s=0.0,
        e2e_sps=450.0,
        strict=True,
        rows=rows,
        stop_at="learner_pqn",
    )
    assert code == speed.STRICT_EXIT
    first, second, third = result["rows"]
    assert first["efficiency"] == pytest.approx(0.9) and "stopped" in second["error"]
    assert third["status"] == "not run (stopped)"
    assert (
        "stopped (SIGTERM) after 1 of 3 rows; the peak after the rows was not measured"
        in result["meta"]["warnings"][-1]
    )
    assert "| pqn_hadamax.py | hadamax | bf16 | not run (stopped) |" in table


def test_main_under_a_budget_gives_each_row_its_limit_and_skips_what_cannot_end(monkeypatch, tmp_path):
    """--row-timeout caps each row's measurements, --budget the peaks (PEAK_S) and which rows start: here
    the fake measurements take no time, so 65 s leave room for the first two rows (limit + closing peak)."""
    rows = ("pqn:hadamax:fp32", "pqn:nature:fp32", "pqn:hadamax:bf16")
    timeouts = []
    code, result, table = fake_run(
        monkeypatch,
        tmp_path,
        [PEAK, PEAK],
        [IDLE, IDLE],
        busy_cpu_s=0.0,
        e2e_sps=450.0,
        strict=False,
        rows=rows,
        timeouts=timeouts,
        more_argv=["--row-timeout", "30", "40", "50", "--budget", "65", "--timeout", "35"],
    )
    assert code == 0
    first, second, third = result["rows"]
    assert first["efficiency"] == pytest.approx(0.9) and second["efficiency"] == pytest.approx(0.9)
    assert third["status"].startswith("not run (time: 65 s of the budget left, the row's limit is 50 s)")
    assert "| pqn_hadamax.py | hadamax | bf16 | not run (time: 65 s" in table
    peaks = [t for kind, t in timeouts if kind == "peak"]
    assert len(peaks) == 2 and all(t == speed.PEAK_S for t in peaks)
    row_parts = [(kind, t) for kind, t in timeouts if kind != "peak"]
    assert [kind for kind, _ in row_parts] == ["env", "learner_pqn", "e2e", "learner_pqn", "e2e"]
    assert all(28 < t <= 30 for _, t in row_parts[:3])  # the first row's 30 s
    assert all(t == 35 for _, t in row_parts[3:])  # --timeout, under the second row's 40 s


def test_a_peak_that_fails_leaves_the_rows_measured(monkeypatch, tmp_path):
    code, result, table = fake_run(
        monkeypatch,
        tmp_path,
        [RuntimeError("peak worker for the peak timed out after 20 s"), PEAK],
        [IDLE, IDLE],
        busy_cpu_s=0.0,
        e2e_sps=450.0,
        strict=True,
    )
    assert code == speed.STRICT_EXIT and result["rows"][0]["efficiency"] == pytest.approx(0.9)
    assert result["meta"]["warnings"] == [
        "the matmul peak before the rows was not measured (peak worker for the peak timed out after 20 s)"
    ]
    assert "before the rows: not measured; after: fp32 100, bf16 400" in table


def test_plan_and_row_limits():
    steps = speed.plan(["a", "b", "c", "d"], [100.0, 50.0, 50.0, 10.0], budget=200.0)
    assert [s["name"] for s in steps] == [
        "matmul peak before the rows",
        "a",
        "b",
        "c",
        "d",
        "matmul peak after the rows",
    ]
    # c would end at 220: skipped in the worst case, so d starts at 170 and the closing peak ends at 200, the budget
    assert [s["end"] for s in steps] == [20.0, 120.0, 170.0, 220.0, 180.0, 200.0]
    assert [s.get("fits") for s in steps] == [None, True, True, False, True, None]
    text = speed.plan_text(steps, 200.0)
    assert (
        "budget 200 s" in text
        and "a" in text
        and "does not fit, so skipped unless the rows before it end early" in text
    )
    assert [s["end"] for s in speed.plan(["a"], [None], budget=None)] == [None, None, None]
    assert speed.row_limits(["a", "b"], [30.0]) == [30.0, 30.0]
    assert speed.row_limits(["a", "b"], [30.0, 40.0]) == [30.0, 40.0] and speed.row_limits(["a"], None) == [None]
    with pytest.raises(SystemExit, match="one value or one per row"):
        speed.row_limits(["a", "b", "c"], [30.0, 40.0])


FAKE_PQN = """
import dataclasses, sys, time


@dataclasses.dataclass
class Args:
    num_envs: int = 4
    num_steps: int = 2


if __name__ == "__main__":
    mode = sys.argv[sys.argv.index("--env-id") + 1]
    print("fake_pqn: 2 updates", flush=True)
    print("step          8/80  SPS      2  return(100)      n/a", flush=True)  # update 1, with its compilation
    time.sleep(60 if mode == "hang" else 0.5)
    print("step         16/80  SPS     10  return(100)      n/a", flush=True)
    time.sleep(60)  # the benchmark stops the run once it has read enough
"""


def test_pqn_end_to_end_reads_the_cumulative_and_the_steady_rate(monkeypatch, tmp_path):
    """run_pqn_as_run on a fake script: the progress line's own SPS (cumulative, compilation included) and the
    rate from the first update's line on; a run that stops printing is killed at its timeout."""
    (tmp_path / "fake_pqn.py").write_text(FAKE_PQN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(speed, "ROOT", tmp_path)
    spec = dict(speed.parse_row("pqn:hadamax:fp32"), module="fake_pqn")
    result = speed.run_pqn_as_run(spec, "steady", speed.QUICK, timeout=30)
    assert result["e2e_sps"] == 10.0 and result["e2e_steps"] == 16
    assert 8 / 5 < result["e2e_steady_sps"] < 8 / 0.5  # 8 steps in about 0.5 s
    started = time.time()
    with pytest.raises(RuntimeError, match="timed out after 2 s"):
        speed.run_pqn_as_run(spec, "hang", speed.QUICK, timeout=2)
    assert time.time() - started < 20


def test_cuda_flags_and_peak_lookup():
    flags = speed.row_flags(speed.parse_row("pqn:hadamax:tf32+compile"), "Pong-v5", "cuda")
    assert flags == ["--env-id", "Pong-v5", "--cuda", "--encoder", "hadamax", "--precision", "tf32", "--compile"]
    autotuned = speed.parse_row("pqn:hadamax:tf32+autotune")
    assert autotuned["autotune"] and not autotuned["compile"]
    assert speed.row_flags(autotuned, "Pong-v5", "cuda")[-1] == "--no-torch-deterministic"
    assert (
        speed.script_args(speed.import_script("pqn_hadamax"), autotuned, "Pong-v5", speed.QUICK).torch_deterministic
        is False
    )
    assert (
        speed.script_args(
            speed.import_script("pqn_hadamax"), speed.parse_row("pqn:nature:bf16"), "Pong-v5", speed.QUICK
        ).torch_deterministic
        is True
    )
    with pytest.raises(SystemExit, match="unknown switch fast"):
        speed.parse_row("pqn:hadamax:tf32+fast")
    mod_args = speed.import_script("dqn_hadamax").Args()
    flags, first = speed.e2e_flags(speed.parse_row("dqn:nature:fp32"), "Pong-v5", speed.QUICK, mod_args)
    assert "--no-cuda" in flags and first == 101 and flags[flags.index("--learning-starts") + 1] == "100"
    assert speed.peak_for({"fp32": 100.0, "bf16": 400.0}, "tf32") == 100.0  # the CPU has no TF32
    assert speed.peak_for({"fp32": 50.0, "tf32": 400.0, "bf16": 800.0}, "tf32") == 400.0
    speed.sync("cpu")  # nothing to wait for on the CPU


# --------------------------------------------------------------------------------------------------
# benchmarks/gpu_check.sh here, where no GPU is visible.
# --------------------------------------------------------------------------------------------------
GPU_CHECK = ROOT / "benchmarks" / "gpu_check.sh"


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is visible: the check would run")
def test_gpu_check_refuses_without_a_gpu(tmp_path):
    out = tmp_path / "out"
    # The tests' own interpreter: `python` on PATH may be another one (an unactivated venv's tests).
    proc = subprocess.run(
        ["bash", str(GPU_CHECK), str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHON=sys.executable),
    )
    assert proc.returncode != 0 and proc.stdout == ""
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("error: no CUDA GPU is visible to torch ") and "is_available() is False" in line
    assert not out.exists()  # nothing written


def test_gpu_check_names_a_missing_wheels_folder(tmp_path):
    shadow = tmp_path / "shadow" / "gymnasium"  # this Python then lacks gymnasium, as the GPU image does
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('hidden by the test')\n")
    env = dict(
        os.environ,
        PYTHONPATH=str(tmp_path / "shadow"),
        GPU_CHECK_WHEELS=str(tmp_path / "no_wheels"),
        PYTHON=sys.executable,
    )
    proc = subprocess.run(
        ["bash", str(GPU_CHECK), "--install-only", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert proc.returncode != 0 and proc.stdout == ""
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("error:") and f"no wheels folder at {tmp_path / 'no_wheels'}" in line
    assert "header of benchmarks/gpu_check.sh" in line and f"Python {sys.version_info[0]}.{sys.version_info[1]}" in line


def test_gpu_check_header_lists_every_dependency():
    """Every distribution gymnasium, ale-py, tyro and tensorboard pull in here (extras aside) is named in
    the header's download instructions, and so is every non-stdlib import of the scripts."""
    from importlib import metadata

    from packaging.requirements import Requirement

    header = "\n".join(line for line in GPU_CHECK.read_text().splitlines() if line.startswith("#")).lower()
    assert "pip download --only-binary=:all:" in header and "--python-version" in header
    assert "--no-index" in header and "--find-links" in header
    seen, todo = set(), ["gymnasium", "ale-py", "tyro", "tensorboard"]
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in seen:
            continue
        seen.add(key)
        for text in metadata.requires(name) or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    missing = sorted(k for k in seen if k not in header and k.replace("-", "_") not in header)
    assert not missing, f"not in gpu_check.sh's header: {missing}"
    imports = set()
    for script in ["pqn_hadamax.py", "dqn_hadamax.py", "c51_hadamax.py", "rainbow_hadamax.py", "benchmarks/speed.py"]:
        imports |= set(re.findall(r"^\s*(?:import|from)\s+(\w+)", (ROOT / script).read_text(), re.M))
    # the project's own modules: pqn_hadamax, and tools/sweep.py (speed.py's machine line; it needs numpy only)
    third_party = imports - set(sys.stdlib_module_names) - {"torch", "pqn_hadamax", "sweep", "__future__"}
    named = {"gymnasium", "ale_py", "tyro", "tensorboard", "numpy", "moviepy", "wandb"}
    assert third_party <= named, third_party - named


def dry_run(tmp_path, **env):
    base = {k: v for k, v in os.environ.items() if not k.startswith("GPU_CHECK_")}  # the check's defaults
    proc = subprocess.run(
        ["bash", str(GPU_CHECK), str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(base, PYTHON=sys.executable, GPU_CHECK_DRY_RUN="1", **env),
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert not (tmp_path / "out").exists()  # nothing written
    rows = re.findall(r"^ +(pqn:\S+) +limit +(\d+) s, ends by +(\d+) s(.*)$", proc.stdout, re.M)
    (budget,) = re.findall(r"budget (\d+) s$", proc.stdout.splitlines()[0])
    (speed_budget,) = re.findall(r"speed.py plan: \d+ rows, budget (\d+) s", proc.stdout)
    (end,) = re.findall(r"the check ends by (\d+) s at the latest", proc.stdout)
    return proc.stdout, rows, int(budget), int(speed_budget), int(end)


def test_gpu_check_dry_run_plans_the_compile_rows_first_within_the_budget(tmp_path):
    out, rows, budget, speed_budget, end = dry_run(tmp_path)
    assert budget == 570 and end <= budget < 600  # the whole check within 10 minutes
    # the DQN family's --compile against eager comes first of all (benchmarks/compile_check.py)
    assert re.findall(r"^    compile (\w+): limit (\d+) s$", out, re.M) == [
        ("dqn", "70"),
        ("c51", "70"),
        ("rainbow", "80"),
    ]
    assert out.index("3a compile_check.py (dqn c51 rainbow): limit 225 s") < out.index("speed.py plan")
    assert [r[0] for r in rows] == [
        "pqn:hadamax:tf32+compile",
        "pqn:hadamax:bf16+compile",
        "pqn:hadamax:tf32",
        "pqn:hadamax:tf32+autotune",
        "pqn:hadamax:bf16",
        "pqn:nature:tf32",
    ]
    fits = [r[3] == ", fits" for r in rows]
    assert fits == [True, False, False, False, False, False]  # the others run only if those before end early
    assert all(int(r[2]) + speed.PEAK_S <= speed_budget for r, f in zip(rows, fits) if f)
    # steps 0-2 counted, then the speed step (its budget 5 s inside its limit), then Pong and its grace
    (speed_limit, speed_end), (pong_limit, pong_end) = re.findall(
        r"^[34] .*: limit (\d+) s, ends by (\d+) s$", out, re.M
    )
    assert int(speed_limit) == speed_budget + 5 and int(pong_end) + 10 == end
    _, rows, budget, _, end = dry_run(tmp_path, GPU_CHECK_BUDGET_S="900")
    assert all(r[3] == ", fits" for r in rows) and end <= budget == 900


def test_gpu_wheels_are_what_the_gpu_image_lacks():
    """benchmarks/gpu_wheels.txt: every distribution gymnasium, ale-py and tyro need (extras aside) beyond
    what the GPU image has (torch, numpy, tensorboard, cloudpickle, typing-extensions), each pinned to a
    version that requirements.txt allows."""
    from importlib import metadata

    from packaging.requirements import Requirement
    from packaging.version import Version

    def key(name):
        return re.sub(r"[-_.]+", "-", name).lower()

    pinned = [
        Requirement(line)
        for line in (ROOT / "benchmarks" / "gpu_wheels.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    versions = {key(r.name): Version(next(iter(r.specifier)).version) for r in pinned}
    assert all(str(next(iter(r.specifier)).operator) == "==" for r in pinned)
    seen, todo = set(), ["gymnasium", "ale-py", "tyro"]
    while todo:
        name = key(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        for text in metadata.requires(name) or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": "", "python_version": "3.12"}):
                todo.append(req.name)
    assert set(versions) == seen - {"numpy", "cloudpickle", "typing-extensions"}
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        if not (line := line.split("#")[0].strip()):
            continue
        req = Requirement(line)
        if key(req.name) in versions:
            assert req.specifier.contains(versions[key(req.name)]), (line, versions[key(req.name)])
