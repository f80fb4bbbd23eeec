"""What a command says as it starts and refuses before it works: Warp's CUDA driver line, the first run's kernel
compile, memory for absurd world counts, unwritable output paths of export and bench, the --checkpoint help, and
the exit codes of the stop signals."""

from __future__ import annotations

import io
import signal
import subprocess
import sys
import threading
import time

import pytest
import warp as wp
from rich.console import Console
from test_export import assert_one_line_error, invoke

from nonprehensile import startup
from nonprehensile.cli import _checkpoint_help
from nonprehensile.sim import memory
from nonprehensile.train import signals


def test_asking_for_the_cpu_keeps_warps_driver_line_off_the_terminal():
    code = ("import warp as wp; wp.config.log_level = wp.LOG_WARNING  # as the command line sets it\n"
            "from nonprehensile.inputs import resolve_device; print(resolve_device('cpu'))")  # fmt: skip
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "cpu", result.stderr
    assert startup.CUDA_DRIVER_LINE not in result.stderr and result.stderr.strip() == ""


def test_a_first_run_says_that_kernels_compile_and_where_they_are_cached(tmp_path, monkeypatch):
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))
    assert not startup.kernels_cached("cpu")
    out = io.StringIO()
    assert startup.announce_compile("cpu", Console(file=out, width=300))
    assert "compiling kernels for the CPU (first run only" in out.getvalue() and str(tmp_path) in out.getvalue()
    module = tmp_path / "wp_nonprehensile.kernels.control_0123abc"
    module.mkdir()
    (module / "wp_nonprehensile.kernels.control_0123abc.cpp").write_text("")
    assert not startup.kernels_cached("cpu")  # the source alone: not built
    (module / "wp_nonprehensile.kernels.control_0123abc.cpu5e3.o").write_bytes(b"")
    assert startup.kernels_cached("cpu") and not startup.kernels_cached("cuda:0")  # a GPU compiles its own
    quiet = io.StringIO()
    assert not startup.announce_compile("cpu", Console(file=quiet))
    assert quiet.getvalue() == ""


def test_absurd_world_counts_are_refused_with_the_memory_they_need():
    with pytest.raises(memory.OutOfMemoryError, match=r"--envs 10,000,000,000: .* need about 480 TB of host memory"):
        memory.check_worlds_fit(10**10, "cpu")
    memory.check_worlds_fit(8, "cpu")  # a smoke run fits anywhere
    assert memory.available_bytes("cpu") > 0
    with pytest.raises(memory.OutOfMemoryError, match="about 0 fit"):
        memory.check_worlds_fit(8, "cpu", extra_bytes_per_world=10**18)
    assert memory.rollout_bytes_per_world(24) == 24 * (52 + 3 * 7 + 6) * 4


@pytest.mark.skipif(sys.platform != "linux", reason="/proc is Linux's")
def test_export_and_bench_refuse_unwritable_outputs(tmp_path):
    from test_export import make_checkpoint

    ck = make_checkpoint(tmp_path / "model_000000.pt")
    result = invoke("export", "--checkpoint", str(ck), "--format", "onnx", "--out", "/proc/x.onnx")
    assert_one_line_error(result, "--out /proc/x.onnx", "cannot write there")
    assert_one_line_error(invoke("export", "--checkpoint", str(ck), "--format", "onnx", "--out", str(tmp_path)),
                          "is a folder")  # fmt: skip
    assert_one_line_error(invoke("bench", "--json", "/proc/x.json", "--device", "cpu"), "--json /proc/x.json")
    result = invoke("bench", "--envs", "999999999999", "--device", "cpu", "--train-envs", "0")
    assert_one_line_error(result, "--envs 999,999,999,999", "memory")


def test_an_existing_output_file_is_checked_without_changing_it(tmp_path):
    from nonprehensile.inputs import check_writable

    path = tmp_path / "keep.json"
    path.write_text("old results")
    assert check_writable(path, "--json") == path and path.read_text() == "old results"
    new = tmp_path / "new.json"
    check_writable(new, "--json")
    assert not new.exists()  # made to try, and removed


def test_checkpoint_help_says_what_happens_without_the_flag(monkeypatch):
    from nonprehensile import inputs

    shipped = inputs.shipped_policy() is not None
    text = _checkpoint_help()
    assert ("default: the policy shipped" in text) == shipped
    assert ("no policy ships with this install yet" in text) == (not shipped)


def test_stop_signals_have_one_exit_code_each():
    assert signals.exit_code(signals.stop_signal(KeyboardInterrupt())) == 130
    assert signals.exit_code(signals.stop_signal(signals.Terminated())) == 143
    assert isinstance(signals.interrupt_for([signal.SIGINT, signal.SIGTERM]), signals.Terminated)
    assert not isinstance(signals.interrupt_for([signal.SIGINT]), signals.Terminated)


def test_a_module_that_builds_for_long_is_announced_and_counted_while_it_builds(monkeypatch):
    # a resumed run has our kernels cached, yet a solver module of another size may build for a minute
    monkeypatch.setattr(startup, "SLOW_MODULE_S", 0.2)
    monkeypatch.setattr(startup, "PROGRESS_EVERY_S", 0.6)
    out = io.StringIO()
    watch = startup._CompileWatch()
    watch.console = Console(file=out, width=300)
    speaker = threading.Thread(target=watch._speak_while_building, daemon=True)
    speaker.start()
    try:
        watch.begin("cached_module")
        watch.end(False)  # a cache hit says nothing
        watch.begin("big_solver_module")
        time.sleep(1.6)
        watch.end(True)
    finally:
        watch.stop.set()
        speaker.join(timeout=2)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("compiling kernels not in Warp's cache") and "cached_module" not in out.getvalue()
    assert any("0 modules in" in line and "now big_solver_module" in line for line in lines[1:]), lines
    assert watch.modules == 1 and watch.building is None


def test_a_run_folder_names_its_latest_checkpoint(tmp_path):
    from nonprehensile.inputs import InputError, resolve_checkpoint

    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    with pytest.raises(InputError, match="holds no checkpoint"):
        resolve_checkpoint(tmp_path / "run")
    for it in (2, 10, 9):
        (folder / f"model_{it:06d}.pt").write_bytes(b"")
    assert resolve_checkpoint(tmp_path / "run") == folder / "model_000010.pt"
    assert resolve_checkpoint(str(folder / "model_000002.pt")) == folder / "model_000002.pt"
