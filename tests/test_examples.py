"""The examples run, at tiny sizes, as a user runs them (a subprocess from the checkout's root): an example that
no longer runs is a broken promise of the README. The FRI dry run is in test_deploy.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("example", "args", "says"),
    [
        ("profile_expert.py", ["--worlds", "2", "--warmup", "5", "--steps", "3"], "PyTorch operations per expert step"),
        ("scripted_catch.py", ["--worlds", "2", "--steps", "30"], ""),
        ("dagger_rounds.py", ["--worlds", "2", "--steps", "8", "--betas", "1,0", "--updates", "2"], ""),
        (
            "sweep.py",
            [
                "--envs",
                "2",
                "--iterations",
                "1",
                "--episodes",
                "2",
                "--log-dir",
                "{tmp}",
                "--variant",
                "std=ppo.init_std=0.2",
            ],
            "| std | ppo.init_std=0.2 | 48 |",
        ),
    ],
    ids=lambda x: x if isinstance(x, str) and x.endswith(".py") else "",
)
def test_the_example_runs(example, args, says, tmp_path):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    result = subprocess.run([sys.executable, str(REPO / "examples" / example), "--device", "cpu", *args],
                            capture_output=True, text=True, timeout=600, cwd=REPO)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert says in result.stdout


def test_a_sweep_variant_splits_its_overrides_but_not_their_values():
    import importlib.util

    spec = importlib.util.spec_from_file_location("sweep", REPO / "examples" / "sweep.py")
    sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweep)
    assert sweep.parse_variant("h=distill.bc_target=student,distill.stage_weights=8,1,8,1,1,6") == (
        "h", ["distill.bc_target=student", "distill.stage_weights=8,1,8,1,1,6"])  # fmt: skip
    assert sweep.parse_variant("base=") == ("base", [])
    with pytest.raises(SystemExit, match="not section.field=value"):
        sweep.parse_variant("x=foo=1")
